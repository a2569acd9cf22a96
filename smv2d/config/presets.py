"""Named experiment presets, each a few-line diff of a base (detectron2 LazyConfig style).

The base, ``ExperimentConfig()``, is the paper's StereoMV2D-S with ResNet-50 at 1408x512 on
nuScenes. VoVNetV2 (the paper's strongest backbone and its AV2 backbone) is not in torchvision,
so the AV2 preset uses ResNet-50; say so when comparing with the paper's Table III.
"""

from __future__ import annotations

from typing import Any

from smv2d.config.io import set_fields
from smv2d.config.schema import ExperimentConfig
from smv2d.errors import ConfigError

# The schema's defaults are the paper's (every stated value checked by tests/test_paper_presets.py).
PAPER_S_R50 = ExperimentConfig(name="stereomv2d-s-r50")


def _derive(base: ExperimentConfig, name: str, diff: dict[str, Any]) -> ExperimentConfig:
    return set_fields(base, {"name": name, **diff})


_T_CONFIG = {"model.decoder_frames": "T", "data.image_size": (1600, 640)}

# The released code's behaviours (docs/reference.md#released-code-vs-paper; the numbers are its differences).
RELEASED_CODE = {
    "model.matching": "appearance",  # 1. motion-aware LN switched off
    "model.detach_matching": True,  # 2. similarity / Sinkhorn / gate statistics detached
    "model.sinkhorn_mode": "released",  # 3. softmax-with-temperature Sinkhorn
    "model.stereo_regularizer": "mlp",  # 5. RoI-averaged cost, MLP D -> 64 -> D
    "model.stereo_depth_readout": "expectation",
    "model.stereo_prior": "topk",  # 6. top-k matches covering 90 % of the mass
    "model.gate_clamp": True,  # 7. gate clamped to [1e-3, 1 - 1e-3]
}

# Our temporal-stereo switches (beyond the paper; docs/user-guide.md#fields-beyond-the-paper-ours, how each was
# found: docs/experiments/stereo-ladder.md): the CPU presets set them, the paper presets leave them at the
# defaults, which are the paper's behaviour.
OUR_STEREO = {
    "model.matching_loss_weight": 1.0,  # supervised matching (SuperGlue NLL on A_t, GT track identities)
    "model.matching_position": True,  # the current side of eq. 7 carries the mono position
    "model.stereo_depth_loss_weight": 1.0,  # direct loss on the stereo depth
    "model.motion_compensation": True,  # prior and warp follow the matched object's velocity
    "model.stereo_min_window": 4.0,  # the search window is at least 4 m deep
    "model.stereo_lift": "mono",  # eq. 15 lifts at the mono branch's (u, v)
    "model.stereo_pixels": True,  # a photometric cost channel beside the learned one
    "model.stereo_window": "prior+mono",  # the sweep spans the temporal prior and the mono depth
    "model.stereo_prior": "argmax",  # the prior centre of the top-1 match, not eq. 9's weighted sum
    "model.stereo_roi_pooling": True,  # one depth distribution per RoI
    "model.stereo_depth_readout": "expectation",  # the softmax expectation (the released code's readout)
    "model.gate_loss_weight": 1.0,  # the gate learns whether stereo beats mono ...
    "model.gate_stereo_confidence": True,  # ... from the sweep's distribution as well as the match
    "model.stereo_cosine_cost": True,  # the learned cost compares feature directions, not magnitudes
    "model.stereo_zncc_logits": True,  # the photometric ZNCC reaches the depth logits directly ...
    "model.stereo_zncc_only": True,  # ... and alone: the learnt regulariser saturates (a plane sweep)
    "model.matching_distance": True,  # a tracker's centre-distance term in the association score
}

# A small CPU configuration for the synthetic world: ResNet-18 trained from scratch, 352x128, a narrow 3D stage
# reading the stride-8 level (objects are a few pixels tall here), and the paper's learned 2D detector, a Faster
# R-CNN (torchvision parts) on FPN levels 8-32 with the light CPU settings of docs/design.md#cost-facts and anchors
# fitted to the world's box heights (docs/experiments/learned-detector.md). The minimum proposal side is the
# released 8 pixels at 1408 wide scaled to this quarter-size input
# (docs/experiments/seed-noise.md#the-lever-was-the-proposal-rule). Two choices differ from the paper's protocol
# (docs/experiments/synth-cpu-history.md): nine scenes streamed at once, one frame each in turn
# (`train.stream_scenes`, ours), the one-process stand-in for the released code's one scene per GPU on 8 GPUs; and
# the released code's detached matching (difference 2 of docs/reference.md#released-code-vs-paper), as on a short
# schedule the matching gradient disturbs the appearance embeddings that also seed the queries (OUR_STEREO then
# trains the matching by our matching loss alone). `--set model.detector=oracle` (projected GT boxes, 5 % jitter,
# 5 % drops, also at test time) gives the 3D stage alone, the diagnostic upper bound.
_SYNTH_CPU = {
    "data.dataset": "synth",
    "data.version": "v1.0-synth",
    "data.train_split": "synth_train",
    "data.val_split": "synth_val",
    "data.image_size": (352, 128),
    "data.num_workers": 0,
    "data.image_cache_mb": 512,  # ours (speed): the world's network-input images stay decoded
    "model.backbone": "resnet18",
    "model.backbone_dcn": False,  # ResNet-18's basic blocks have no 3x3 conv2 of the bottleneck's role
    "model.frozen_stages": 0,
    "model.frozen_bn": False,
    "model.fpn_channels": 128,
    "model.feature_stride": 8,
    "model.fpn_strides": (8, 16),
    "model.detector_strides": (8, 16, 32),  # the paper's five are 4-64 (docs/experiments/learned-detector.md)
    "model.prior_validity": True,  # ours: eq. 20 made effective (the literal rule never fires with Sinkhorn)
    "model.detach_matching": True,
    "model.embed_dims": 128,
    "model.num_heads": 4,
    "model.ffn_dims": 512,
    "model.decoder_layers": 3,
    "model.pe_depth_bins": 32,
    "model.max_proposals_per_view": 30,
    "model.min_proposal_size": 2.0,  # the released 8 px at 1408 px wide, scaled to 352
    "model.rpn_post_nms_top_n": 150,  # ~4 objects per view: 150 RPN proposals, 32 sampled RoIs (speed)
    "model.box_batch_size_per_image": 32,
    "model.box_head_dims": 256,
    "model.rpn_anchor_scales": (1, 2, 4),  # 8-128 px anchors: the world's boxes are 7-128 px tall (median 29)
    "model.detector": "faster_rcnn",
    "model.box_score": "3d_x_2d",  # ours: a box's score times its proposal's 2D score (docs/experiments/learned-detector.md)
    "train.epochs": 7,
    "train.mode": "stream",
    "train.stream_scenes": 9,  # ours (speed): the default world's nine training scenes streamed at once
    "train.lr": 5e-4,
    "train.backbone_lr_mult": 1.0,
    "train.warmup_iters": 100,
    "train.amp": False,
    "train.checkpoint_interval": 500,
    "train.log_interval": 20,
}

# synth-cpu-paper: the same CPU schedule with the paper's temporal stereo as written (trained matching, the
# literal eq. 20 rule, none of our switches); the ladder's "paper-faithful" rung.
PAPER_STEREO = {"model.detach_matching": False, "model.prior_validity": False}

# Ours: the CPU preset in which the temporal-stereo branch earns its place, trained in two stages by
# `make demo`. Stage 1, `synth-cpu-image`, plays the part of the paper's pretrained backbone: synth-cpu with
# mono queries (so the image stage owes nothing to the branch it is then used to measure). Stage 2,
# `synth-cpu-stereo`, loads that run's backbone + FPN frozen (model.pretrained, a path relative to the working
# directory as mmdetection's `load_from`) and trains the 3D stage with the switches below: the RoIs the moving
# head calls moving keep the mono prior, a log-depth prior around the temporal prior, the branch trained on its
# own losses. Seeds then vary the 3D stage alone, as the paper's rows all start from one set of pretrained
# weights; trained jointly from scratch, the image stage's seed noise swamps the branch's gain. The numbers,
# with and without STEREO_CPU: docs/experiments/stereo-preset.md (seed noise: docs/experiments/seed-noise.md).
STEREO_CPU = {
    "model.moving_head_loss_weight": 1.0,  # a head classifies which RoIs move ...
    "model.moving_head_roi_features": True,  # ... from their RoI features too ...
    "model.stereo_static_only": True,  # ... and those it calls moving get no sweep (eq. 20's mono case)
    "model.stereo_prior_weight": 50.0,  # the sweep's posterior: a Gaussian prior in log depth around eq. 12's
    "model.stereo_isolated": True,  # the branch trains on its own losses (the image stage as with mono)
}
_IMAGE_STAGE = {
    "model.query": "mono",
    "train.detector_pretrain_iters": 540,  # ours: 3 of the 7 epochs train the 2D detector alone, then jointly
}
IMAGE_STAGE_CHECKPOINT = "work_dirs/synth-cpu-image/latest.pth"
"""Where `synth-cpu-stereo` reads its frozen image stage: the latest checkpoint of `smv2d train synth-cpu-image`."""
_FROZEN_IMAGE_STAGE = {
    "model.pretrained": IMAGE_STAGE_CHECKPOINT,
    "model.freeze_image_stage": True,
    "model.freeze_detector2d": True,  # the image stage's Faster R-CNN proposes, frozen
    "model.feature_cache_mb": 1024,  # (speed, the same numbers) the 180 training samples' features stay in memory
}

# Argoverse 2: 150 m evaluation range (paper Sec. IV-A), so the reference-point range covers it.
_AV2 = {
    "data.dataset": "av2",
    "data.version": "",
    "data.train_split": "train",
    "data.val_split": "val",
    "data.point_cloud_range": (-152.4, -152.4, -5.0, 152.4, 152.4, 3.0),
}

PRESETS: dict[str, ExperimentConfig] = {
    p.name: p
    for p in [
        PAPER_S_R50,
        _derive(PAPER_S_R50, "stereomv2d-t-r50", _T_CONFIG),
        _derive(PAPER_S_R50, "stereomv2d-s-r101", {"model.backbone": "resnet101", "data.image_size": (1600, 640)}),
        _derive(PAPER_S_R50, "stereomv2d-t-r101", {"model.backbone": "resnet101", **_T_CONFIG}),
        _derive(PAPER_S_R50, "stereomv2d-s-r50-released", RELEASED_CODE),
        _derive(
            PAPER_S_R50,
            "stereomv2d-t-r50-av2",
            {**_AV2, "data.image_size": (960, 640), "model.decoder_frames": "T", "train.epochs": 6},
        ),
        _derive(PAPER_S_R50, "synth-cpu", {**_SYNTH_CPU, **OUR_STEREO}),
        _derive(PAPER_S_R50, "synth-cpu-paper", {**_SYNTH_CPU, **PAPER_STEREO}),
        _derive(PAPER_S_R50, "synth-cpu-image", {**_SYNTH_CPU, **OUR_STEREO, **STEREO_CPU, **_IMAGE_STAGE}),
        _derive(PAPER_S_R50, "synth-cpu-stereo", {**_SYNTH_CPU, **OUR_STEREO, **STEREO_CPU, **_FROZEN_IMAGE_STAGE}),
        _derive(PAPER_S_R50, "synth-av2-cpu", {**_SYNTH_CPU, **OUR_STEREO, **_AV2, "data.dataset": "synth-av2"}),
    ]
}

PRESET_SUMMARIES = {
    "stereomv2d-s-r50": "paper Table I; the ablation base",
    "stereomv2d-t-r50": "paper Table I",
    "stereomv2d-s-r101": "paper Table I",
    "stereomv2d-t-r101": "paper Table I",
    "stereomv2d-s-r50-released": "S-R50 with the released code's behaviours",
    "stereomv2d-t-r50-av2": "paper Table III (R50: no VoVNetV2 in torchvision)",
    "synth-cpu": "CPU, synthetic world (nuScenes format), with our temporal-stereo switches",
    "synth-cpu-paper": "synth-cpu with the paper's temporal stereo as written (none of our switches)",
    "synth-cpu-image": "stage 1 of make demo: synth-cpu's image stage, trained with mono queries",
    "synth-cpu-stereo": "stage 2 of make demo: the 3D stage with our stereo switches on synth-cpu-image's frozen image stage",
    "synth-av2-cpu": "CPU, synthetic world (AV2 format), with our temporal-stereo switches",
}


def get_preset(name: str) -> ExperimentConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}") from None


def resolve(preset_or_file: str) -> ExperimentConfig:
    """A preset name, or the path of a TOML config file (keys left out take the defaults)."""
    if preset_or_file in PRESETS:
        return PRESETS[preset_or_file]
    if preset_or_file.endswith(".toml"):
        from smv2d.config.io import load

        return load(preset_or_file)
    raise ConfigError(f"{preset_or_file!r} is neither a preset ({', '.join(PRESETS)}) nor a .toml config file")
