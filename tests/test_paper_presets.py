"""The paper presets are literal. Every value below is written from the paper (Sec. IV-B, Implementation Details,
and the method's equations) or, where the paper is silent, from the released config (docs/reference.md
#released-config-values), not from presets.py: a drift of a preset or of a schema default fails here."""

import pytest

from smv2d.config.io import to_dict
from smv2d.config.presets import PRESETS, RELEASED_CODE
from smv2d.config.schema import ExperimentConfig
from smv2d.model.build import build_model, image_strides

PAPER = "paper IV-B"
RELEASED = "released config"

# field -> (value, source), for every paper preset
STATED = {
    "model.detector": ("faster_rcnn", f"{PAPER}: Faster R-CNN as the 2D detector"),
    "model.backbone_dcn": (True, f"{PAPER}: deformable convolutions in stages 3 and 4 (ResNet-50 / 101)"),
    "model.detector_strides": ((4, 8, 16, 32, 64), f"{PAPER}: an FPN with five multi-scale feature levels"),
    "model.decoder_layers": (6, f"{PAPER}: l = 6"),
    "model.roi_size": (7, f"{PAPER}: H_roi = W_roi = 7"),
    "model.eps": (1e-6, f"{PAPER}: epsilon"),
    "model.loss_cls3d_weight": (0.2, f"{PAPER}: lambda_1"),
    "model.loss_reg3d_weight": (0.025, f"{PAPER}: lambda_2"),
    "model.prior_validity": (False, "eq. 20: history wherever rho_real > eps, no other rule"),
    "model.query": ("mixed", "Table IV: the full model's gated mono + stereo queries"),
    "model.fusion": ("statistic", "eq. 16-20: the statistic gating"),
    "model.matching": ("motion3d", "eq. 2-6: motion-aware matching"),
    "model.stereo_region": ("roi", "Table VII: the RoI region"),
    "model.sinkhorn_mode": ("entropic", "eq. 8: entropic Sinkhorn iterations"),
    "model.detach_matching": (False, "eq. 21: the matching learns from the detection loss"),
    "train.lr": (2e-4, f"{PAPER}: AdamW, initial learning rate"),
    "train.weight_decay": (0.01, f"{PAPER}: weight decay"),
    # where the paper is silent
    "model.rpn_anchor_scales": ((8,), f"{RELEASED}: mmdetection's one anchor size per level"),
    "model.frozen_stages": (1, f"{RELEASED}: stem + stage 1 frozen"),
    "model.frozen_bn": (True, f"{RELEASED}: BatchNorm frozen"),
    "model.feature_stride": (16, f"{RELEASED}: the 3D head reads stride 16"),
    "model.proposal_score_thr": (0.05, f"{RELEASED}: proposal rules"),
    "model.max_proposals_per_view": (75, f"{RELEASED}: proposal rules"),
    "model.proposal_nms_iou": (0.6, f"{RELEASED}: proposal rules"),
    "model.min_proposal_size": (8.0, f"{RELEASED}: proposal rules"),
    "model.gt_complement_iou": (0.4, f"{RELEASED}: missed GT boxes added in training"),
    "model.embed_dims": (256, f"{RELEASED}: decoder width"),
    "model.num_heads": (8, f"{RELEASED}: decoder heads"),
    "model.ffn_dims": (2048, f"{RELEASED}: decoder FFN"),
    "model.dropout": (0.1, f"{RELEASED}: decoder dropout"),
    "model.pe_depth_bins": (64, f"{RELEASED}: 3D position embedding"),
    "model.pe_depth_range": ((1.0, 61.2), f"{RELEASED}: 3D position embedding"),
    "model.max_boxes_per_sample": (300, f"{RELEASED}: boxes kept per sample"),
    "model.code_weights": ((1.0,) * 6 + (1.5, 1.5, 2.0, 2.0), f"{RELEASED}: box code weights"),
    "model.box_score": ("3d", f"{RELEASED}: NMS-free decoding, the 3D class probability"),
    "train.backbone_lr_mult": (0.25, f"{RELEASED}: backbone lr x 0.25"),
    "train.grad_clip": (20.0, f"{RELEASED}: gradient-norm clip"),
    "train.min_lr_ratio": (1e-3, f"{RELEASED}: cosine decay to 1e-3 x lr"),
    "train.detector_pretrain_iters": (0, f"{PAPER}: the detector comes pretrained (nuImages), trained jointly"),
}
NUSCENES_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
PER_PRESET = {
    "stereomv2d-s-r50": {
        "model.backbone": "resnet50",
        "model.decoder_frames": "S",
        "data.image_size": (1408, 512),
        "train.epochs": 72,
        "data.dataset": "nuscenes",
        "data.point_cloud_range": NUSCENES_RANGE,
    },
    "stereomv2d-t-r50": {
        "model.backbone": "resnet50",
        "model.decoder_frames": "T",
        "data.image_size": (1600, 640),
        "train.epochs": 72,
        "data.dataset": "nuscenes",
    },
    "stereomv2d-s-r101": {"model.backbone": "resnet101", "model.decoder_frames": "S", "data.image_size": (1600, 640)},
    "stereomv2d-t-r101": {"model.backbone": "resnet101", "model.decoder_frames": "T", "data.image_size": (1600, 640)},
    "stereomv2d-t-r50-av2": {
        "model.decoder_frames": "T",  # Table III: StereoMV2D-T
        "model.backbone": "resnet50",  # ours: Table III's VoVNetV2 is not in torchvision
        "data.dataset": "av2",
        "data.version": "",  # the AV2 sensor dataset's layout: no nuScenes version folder
        "data.train_split": "train",
        "data.val_split": "val",
        "data.image_size": (960, 640),  # paper IV-B
        "train.epochs": 6,  # paper IV-B
        "data.point_cloud_range": (-152.4, -152.4, -5.0, 152.4, 152.4, 3.0),  # Table III: a 150 m range
    },
}


def value(cfg, key):
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


@pytest.mark.parametrize("preset", sorted(PER_PRESET))
def test_every_stated_value_of_a_paper_preset(preset):
    cfg, stated = PRESETS[preset], {**STATED, **{k: (v, "Table I / IV-B") for k, v in PER_PRESET[preset].items()}}
    wrong = [
        f"{key} = {value(cfg, key)!r}, stated {want!r} ({source})"
        for key, (want, source) in stated.items()
        if value(cfg, key) != want
    ]
    assert not wrong, f"{preset} drifted from the paper:\n" + "\n".join(wrong)


@pytest.mark.parametrize("preset", sorted(PER_PRESET))
def test_a_paper_preset_sets_nothing_the_paper_does_not_state(preset):
    """Everything a paper preset changes from the schema's defaults is in the table above: no switch of ours, no
    CPU setting, slips into it (the defaults of our switches are their off positions)."""
    default, cfg = to_dict(ExperimentConfig()), to_dict(PRESETS[preset])
    changed = {
        f"{section}.{k}" for section in ("data", "model", "train", "eval") for k in cfg[section]
        if cfg[section][k] != default[section][k]
    }  # fmt: skip
    assert changed <= set(PER_PRESET[preset]) | set(STATED)


def test_the_released_preset_is_the_paper_preset_plus_the_released_behaviours():
    released, paper = to_dict(PRESETS["stereomv2d-s-r50-released"]), to_dict(PRESETS["stereomv2d-s-r50"])
    changed = {f"model.{k}" for k in released["model"] if released["model"][k] != paper["model"][k]}
    assert changed == {k for k, v in RELEASED_CODE.items() if value(PRESETS["stereomv2d-s-r50"], k) != v}


def test_the_cpu_presets_override_the_paper_visibly():
    """ResNet-18 has no DCN; the CPU presets' detector reads 8-32; eq. 20 made effective is ours."""
    for name in ("synth-cpu", "synth-cpu-image", "synth-cpu-stereo", "synth-av2-cpu"):
        m = PRESETS[name].model
        assert (m.backbone, m.backbone_dcn, m.detector_strides, m.prior_validity) == (
            "resnet18", False, (8, 16, 32), True
        )  # fmt: skip
    assert PRESETS["synth-cpu-paper"].model.prior_validity is False


def test_the_paper_preset_builds_five_fpn_levels_and_dcn_in_stages_3_and_4():
    m = PRESETS["stereomv2d-s-r50"].model
    assert image_strides(m) == [4, 8, 16, 32, 64]
    model = build_model(PRESETS["stereomv2d-s-r50"])
    assert list(model.backbone.strides) == ["p2", "p3", "p4", "p5", "p6"]
    names = {n for n, _ in model.backbone.named_modules() if n.endswith("conv2.conv_offset")}
    assert names and all(n.startswith(("body.layer3.", "body.layer4.")) for n in names)
    rpn_levels = model.detector2d.featmap_names
    assert rpn_levels == ["p2", "p3", "p4", "p5", "p6"]
    assert model.detector2d.roi_heads.box_roi_pool.featmap_names == ["p2", "p3", "p4", "p5"]  # mmdet's RoI extractor
