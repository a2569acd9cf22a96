"""Typed experiment config: frozen dataclasses for data, model, train and eval.

The defaults are the paper's StereoMV2D-S with ResNet-50 at 1408x512 on nuScenes (Sec. IV-B);
presets (``presets.py``) and ablation rows are small diffs of it. Every ablation axis is a
field (docs/design.md#ablation-axes-are-config-fields); the released code's differences from
the paper (docs/reference.md#released-code-vs-paper) are named switches whose defaults follow
the paper.

Each field carries a docstring (the string literal below it); ``field_docs`` reads them so
that ``smv2d config show`` can print them as TOML comments.
"""

from __future__ import annotations

import ast
import functools
import inspect
import textwrap
from dataclasses import dataclass, field
from typing import Literal

from smv2d.errors import ConfigError

DatasetName = Literal["synth", "synth-av2", "nuscenes", "av2"]
BackboneName = Literal["resnet18", "resnet34", "resnet50", "resnet101"]
DetectorName = Literal["faster_rcnn", "yolox", "oracle"]
QueryStrategy = Literal["fixed", "mono", "stereo", "mixed"]
FusionName = Literal["statistic", "avg", "attn"]
MatchingName = Literal["appearance", "motion2d", "motion3d"]
StereoRegion = Literal["roi", "center"]
DecoderFrames = Literal["S", "T"]


MAX_EGO_SPEED = 40.0
"""The fastest mean ego speed (m/s) of the synthetic world: 144 km/h, above any street's (and the probes' 12 m/s)."""
MAX_OCCLUDERS = 64
"""The most static occluders per synthetic scene (the default is 8; the occluder probe goes to 16)."""


def _require(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{where}: {message}")


@dataclass(frozen=True)
class DataConfig:
    """Which dataset is read and how its images are prepared."""

    dataset: DatasetName = "nuscenes"
    """`synth` / `synth-av2`: the embedded synthetic world in nuScenes / AV2 format (no dataroot); `nuscenes` or
    `av2`: a copy on disk in that format at `dataroot` (real data, or a world written by `smv2d data synth`)."""
    dataroot: str = ""
    """Dataset root folder of `nuscenes` / `av2` (required there); must stay empty for `synth` / `synth-av2`."""
    synth_world: Literal["default", "small"] = "default"
    """Which embedded world an empty dataroot opens: default (18 scenes x 20 frames, 800x450; 9 train, 9 val) or small
    (4 scenes x 6 frames, 400x225; for smoke runs)."""
    world_ego_speed: float = 8.0
    """Synthetic world only: mean ego speed in m/s (0 = a parked ego, no temporal baseline). Every `world_*` field
    changes what the embedded world contains; a world is generated on first use and cached by its parameters."""
    world_moving_fraction: float = 0.5
    """Synthetic world only: probability that an object of a class that can move is moving."""
    world_new_object_rate: float = 0.15
    """Synthetic world only: fraction of objects that appear mid-scene (no previous frame to match)."""
    world_occluders: int = 8
    """Synthetic world only: static unannotated occluders (walls, kiosks, pillars) per scene."""
    world_orientation_cues: Literal["faces", "two-tone"] = "faces"
    """Synthetic world only (ours): what shows an object's heading. `faces`: marked front and back faces (generator
    version 3), seen only when the front or back is in view; `two-tone`: also the front half of every vehicle, cycle
    and pedestrian lighter and the back half darker, visible from the side."""
    world_seed: int = 0
    """Synthetic world only: the world's random seed (another seed = another set of scenes)."""
    version: str = "v1.0-trainval"
    """nuScenes version folder under the dataroot (e.g. v1.0-trainval, v1.0-mini, v1.0-synth); unused for AV2."""
    train_split: str = "train"
    """Split trained on: a nuScenes split name, a key of `<version>/splits.json`, or an AV2 split folder."""
    val_split: str = "val"
    """Split evaluated on (same naming as train_split)."""
    image_size: tuple[int, int] = (1408, 512)
    """Network input size (width, height) after resize and crop; intrinsics are updated to match."""
    crop_bottom: bool = True
    """Keep the bottom of the resized image when cropping to the input aspect (the road), as PETR/MV2D do."""
    num_workers: int = 4
    """DataLoader worker processes (0 loads in the main process)."""
    image_cache_mb: int = 0
    """Ours (speed, the same pixels): keep up to this many MB of decoded, resized network-input images in RAM during
    training (per loading process), as detection trainers' `cache = ram`; resize and crop are deterministic, so a hit is
    what decoding again gives. 0 = decode every time."""
    point_cloud_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    """Ego-frame box (x_min, y_min, z_min, x_max, y_max, z_max) in metres used to normalise reference points."""

    def __post_init__(self):
        w, h = self.image_size
        _require(
            w > 0 and h > 0 and w % 32 == 0 and h % 32 == 0,
            "data.image_size",
            f"{w}x{h} is not valid: width and height must be positive multiples of 32 (e.g. 704x256)",
        )
        _require(self.num_workers >= 0, "data.num_workers", f"{self.num_workers} must be >= 0")
        _require(self.image_cache_mb >= 0, "data.image_cache_mb", f"{self.image_cache_mb} must be >= 0 (0 = off)")
        _require(
            0 <= self.world_ego_speed <= MAX_EGO_SPEED,
            "data.world_ego_speed",
            f"{self.world_ego_speed} must be in [0, {MAX_EGO_SPEED:g}] m/s (0 = parked; {MAX_EGO_SPEED:g} m/s = "
            f"{MAX_EGO_SPEED * 3.6:g} km/h)",
        )
        for name in ("world_moving_fraction", "world_new_object_rate"):
            _require(0.0 <= getattr(self, name) <= 1.0, f"data.{name}", f"{getattr(self, name)} must be in [0, 1]")
        _require(
            0 <= self.world_occluders <= MAX_OCCLUDERS,
            "data.world_occluders",
            f"{self.world_occluders} must be in 0..{MAX_OCCLUDERS} (static occluders per scene)",
        )
        _require(self.world_seed >= 0, "data.world_seed", f"{self.world_seed} must be >= 0 (a random seed)")
        lo, hi = self.point_cloud_range[:3], self.point_cloud_range[3:]
        _require(
            all(a < b for a, b in zip(lo, hi)),
            "data.point_cloud_range",
            f"{list(self.point_cloud_range)}: each minimum must be below its maximum",
        )


@dataclass(frozen=True)
class ModelConfig:
    """The StereoMV2D network (Fig. 2) and every ablation switch of Tables IV-VIII."""

    backbone: BackboneName = "resnet50"
    """torchvision ResNet depth of the image backbone."""
    pretrained: str = ""
    """Path to starting weights (never downloaded; empty = from scratch): a torchvision / mmdetection ResNet state dict,
    an mmdetection Faster / Mask R-CNN checkpoint (trunk, FPN, Faster R-CNN; `smv2d.model.mmdet_weights`) or our
    backbone's ('body.*', 'fpn.*'). What loaded is listed in `<work dir>/pretrained_load.csv`."""
    backbone_dcn: bool = True
    """The paper's backbone (Implementation Details: "deformable convolutions are used in stages 3 and 4"; the released
    config's too): modulated deformable convolutions (DCNv2, torchvision's `deform_conv2d` with a mask) as the 3x3
    conv of every block of ResNet stages 3-4 (`layer3`, `layer4`), their offsets / masks from a `conv2.conv_offset`
    conv initialised to zero, as mmcv's ModulatedDeformConv2dPack. As in the paper, for ResNet-50 / 101 only: the basic
    blocks of ResNet-18 / 34 build without (the CPU presets say false). False: a plain ResNet."""
    frozen_stages: int = 1
    """Backbone stages whose weights are frozen (0 = none; 1 = stem + stage 1, as the released config)."""
    frozen_bn: bool = True
    """Freeze BatchNorm statistics and affine parameters in the backbone."""
    freeze_image_stage: bool = False
    """Ours (an ablation protocol): backbone + FPN frozen whole (no gradient, BatchNorm statistics fixed), typically
    from `model.pretrained`, so that only the 2D detector and the 3D stage train, on the same features for every row.
    False = the paper's (the image stage trains, apart from `frozen_stages`)."""
    freeze_detector2d: bool = False
    """Ours (the demo's stage 2, the tables' warm start): with `model.freeze_image_stage`, the learned 2D detector is
    frozen too, loaded with the image stage from `model.pretrained` (one of our checkpoints with the same
    `model.detector`); it then proposes the same boxes every epoch, so its detections are kept with the cached features.
    In training the GT boxes it missed are still added. False = the detector trains (with its 2D losses)."""
    feature_cache_mb: int = 0
    """Ours (speed, the same numbers): with `model.freeze_image_stage`, keep the FPN features of the most recently seen
    training samples (by sample token and image size) up to this many MB, so the frozen image stage runs once per
    sample and not once per epoch (evaluation, which sees each sample once, does not cache). 0 = off."""
    feature_cache_dir: str = ""
    """Ours (speed, the same numbers): with `model.freeze_image_stage`, a folder where the training samples' FPN
    features are written by the first run and read by later ones, in a subfolder per hash of the image stage's weights
    and inputs (other weights never read them); evaluation does not read it. Empty = off."""
    fpn_channels: int = 256
    """Channels of every FPN level."""
    image_bf16: bool = False
    """Ours (speed): backbone + FPN under bfloat16 autocast, at training and eval, on the CPU (worth it with AMX /
    AVX512-BF16) or CUDA; the features come back in float32, so the 3D stage stays float32. False = float32 (CUDA AMP
    aside) (docs/experiments/speed.md)."""
    feature_stride: int = 16
    """FPN level (image stride) read by the 3D stage: RoIAlign, RTSM and the decoder."""
    fpn_strides: tuple[int, ...] = (8, 16, 32)
    """FPN levels (image strides) the backbone builds for the 3D stage; those the 2D detector reads
    (`model.detector_strides` for Faster R-CNN, 8-32 for YOLOX, none for the oracle) are always added. With the
    oracle, (8, 16) drops ResNet stage 4."""
    detector_strides: tuple[int, ...] = (4, 8, 16, 32, 64)
    """Faster R-CNN: the FPN levels its RPN reads (its box head's RoIAlign those up to 32). The paper's five levels
    (Implementation Details; mmdetection's FPN `num_outs=5`, the stride-64 level max-pooled from stride 32, as the
    released config's nuImages detector). The CPU presets read 8-32 (docs/experiments/learned-detector.md)."""
    embed_dims: int = 256
    """Query / token width of the 3D stage (C in the paper)."""

    detector: DetectorName = "faster_rcnn"
    """2D detector sharing the backbone (Table VIII); `oracle` = projected GT boxes, for 3D-only studies."""
    oracle_jitter: float = 0.05
    """Oracle detector: box jitter as a fraction of the box size (standard deviation)."""
    oracle_drop: float = 0.05
    """Oracle detector: probability of dropping each GT box."""
    proposal_score_thr: float = 0.05
    """Minimum 2D detection score kept as a proposal."""
    max_proposals_per_view: int = 75
    """At most this many proposals per camera (75 x 6 views = 450 queries)."""
    proposal_nms_iou: float = 0.6
    """IoU threshold of the class-agnostic NMS over a view's proposals."""
    min_proposal_size: float = 8.0
    """Proposals with a side shorter than this (input pixels) are dropped."""
    gt_complement_iou: float = 0.4
    """Training: a GT 2D box whose best IoU with any detection is below this is added as a proposal."""
    rpn_anchor_scales: tuple[int, ...] = (8,)
    """Faster R-CNN: anchor sizes per FPN level as multiples of its stride (each with ratios 0.5, 1, 2). (8,) is
    mmdetection's one size per level, the released config's (and what loading an mmdetection RPN needs); the CPU
    presets' (1, 2, 4) are fitted to the synthetic world's box heights (ours)."""
    rpn_post_nms_top_n: int = 1000
    """Faster R-CNN: RPN proposals kept per image after NMS (training and test)."""
    box_batch_size_per_image: int = 512
    """Faster R-CNN: RoIs sampled per image for the box head loss."""
    box_head_dims: int = 1024
    """Faster R-CNN: width of the two-layer box head."""

    roi_size: int = 7
    """RoIAlign output size H_roi = W_roi (Sec. IV-B)."""
    query: QueryStrategy = "mixed"
    """Query generation (Table IV): `fixed` learnable points, `mono` (MV2D), `stereo` only, `mixed` (gated, the paper)."""
    num_fixed_queries: int = 900
    """Number of learnable reference points when query = fixed (Table IV: 300 / 900 / 1500)."""
    fusion: FusionName = "statistic"
    """Mono/stereo fusion (Table V): `statistic` gating (eq. 16-20), plain `avg`, or `attn` over the matched history."""
    attn_top_k: int = 4
    """fusion = attn: number of top-matched previous RoIs attended to."""
    matching: MatchingName = "motion3d"
    """MASM matching cue (Table VI): `appearance` only, `motion2d` (RoI image coords as motion), `motion3d` (eq. 2-6)."""
    sinkhorn_iters: int = 20
    """Log-domain Sinkhorn iterations (eq. 8)."""
    stereo_region: StereoRegion = "roi"
    """RTSM execution region (Table VII): every RoI pixel (`roi`) or only the RoI centre (`center`)."""
    stereo_depths: int = 8
    """D, depth hypotheses per RoI (eq. 13)."""
    stereo_alpha: float = 1.2
    """alpha, the depth interval [d/alpha, alpha*d] around the prior depth (eq. 13)."""
    gate_hidden_dims: int = 32
    """Hidden width of the two-layer gating MLP f_theta (eq. 20)."""
    eps: float = 1e-6
    """epsilon of eq. 18 and eq. 20 (Sec. IV-B)."""

    decoder_frames: DecoderFrames = "S"
    """Decoder cross-attention: `S` current-frame RoIs only, `T` also the previous frame's RoIs."""
    decoder_prev_rois: int = 4
    """T-config: each query also attends to this many of its top matched previous-frame RoIs."""
    decoder_layers: int = 6
    """Number of sparse decoder layers (l = 6)."""
    decoder_project_once: bool = True
    """Ours (speed; the same outputs within float tolerance, the same parameters): the cross-attention projects every
    RoI token to K / V once per layer and gathers them per query. False: each query projects its own copy of its key set
    (nn.MultiheadAttention on the gathered keys; the reference of `smv2d bench --compare`)."""
    stereo_correlate_first: bool = True
    """Ours (speed; the same outputs within float tolerance, the same parameters): RTSM's feature cost correlates each
    reference pixel with each source-RoI pixel once (r^2 x r^2 per RoI) and samples that bilinearly at the warped
    positions (sampling is linear). False: sample the C channels at all P x D positions, then multiply."""
    num_heads: int = 8
    """Attention heads in the decoder."""
    ffn_dims: int = 2048
    """Hidden width of the decoder feed-forward network."""
    dropout: float = 0.1
    """Dropout in the decoder."""
    pe_depth_bins: int = 64
    """Depth bins of the PETR-style 3D position embedding RoI-aligned with the features."""
    pe_depth_range: tuple[float, float] = (1.0, 61.2)
    """Depth range (m) of the 3D position embedding bins."""
    max_boxes_per_sample: int = 300
    """Post-processing keeps at most this many boxes per sample."""
    box_score: Literal["3d", "3d_x_2d"] = "3d"
    """The score of a 3D box: `3d` = the 3D head's class probability (the paper's, NMS-free decoding); `3d_x_2d`
    (ours) = times the 2D detector's score of the proposal its query came from (per-RoI queries; inference only),
    so that a box lifted from a doubtful proposal ranks below one from a sure proposal, as a two-stage detector's
    cascade does."""
    loss_cls3d_weight: float = 0.2
    """lambda_1 of eq. 21 (3D focal classification loss)."""
    loss_reg3d_weight: float = 0.025
    """lambda_2 of eq. 21 (3D L1 box regression loss)."""
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.5, 1.5, 2.0, 2.0)
    """Per-dimension weights of the box code (cx, cy, log w, log l, cz, log h, sin, cos, vx, vy) in the L1 loss."""

    # The released code's behaviours (docs/reference.md#released-code-vs-paper, 2-7); defaults follow the paper.
    detach_matching: bool = False
    """Released code: A_t, its similarity and the gate statistics carry no gradient: the detection losses never
    reach the matching (with model.matching_loss_weight > 0 it is trained by that loss alone)."""
    sinkhorn_mode: Literal["entropic", "released"] = "entropic"
    """`entropic` log-domain Sinkhorn with a dummy column (paper) or the released softmax-with-temperature variant."""
    stereo_regularizer: Literal["cnn3d", "mlp"] = "cnn3d"
    """Cost-volume regulariser: a 3D CNN (paper) or the released RoI-averaged MLP (D -> 64 -> D)."""
    stereo_sweep: bool = True
    """True = the paper: the eq. 13-14 plane sweep gives the stereo depth. Ours (a diagnostic rung): False = no sweep,
    the stereo depth is eq. 12's temporal prior depth itself (the association alone) and the gate's sweep statistics
    are zero, so that a report shows what the cost volume adds over the tracking (the ladder's "temporal prior
    only")."""
    stereo_prior_weight: float = 0.0
    """Ours: w > 0 adds -w (log d - log d_prior)^2 to the depth logit of every hypothesis d, a Gaussian prior in log
    depth around the eq. 12 prior (the sweep's posterior), since a weak ZNCC profile's expectation falls to the window's
    centre while a static object's temporal prior is closer. 0 = the paper, uniform (docs/experiments/motion.md)."""
    stereo_depth_readout: Literal["argmax", "expectation"] = "argmax"
    """Per-pixel argmax averaged over the RoI (paper) or the released code's softmax expected depth."""
    stereo_prior: Literal["weighted", "topk", "argmax"] = "weighted"
    """Prior centre: all-row weighted sum (eq. 9), the released top-k matches covering 90 % of the mass, or
    (ours) the centre of the top-1 match n* alone, which a soft row cannot mix with its neighbours' centres."""
    gate_clamp: bool = False
    """Released code: clamp the gate to [1e-3, 1 - 1e-3]."""

    prior_validity: bool = False
    """Ours (eq. 20 made effective; the CPU presets set it, as the literal rule rho_real <= eps never fires with
    Sinkhorn): a RoI has history only if its row's argmax is a real column (not the dummy) and its eq. 9 prior lies in
    front of the camera and projects near its RoI; otherwise the mono prior is used (eq. 20's intent). False = the
    paper's literal rule (history wherever rho_real > eps; priors behind the camera clamped to 0.5 m)."""

    # Ours, beyond the paper (defaults keep the paper); the findings are in docs/experiments/ (stereo-ladder.md first).
    matching_loss_weight: float = 0.0
    """Ours: weight of a SuperGlue-style negative log-likelihood on A_t from GT track identities (the previous
    RoIs of the same object, or the dummy for a new object). 0 = the paper (matching learnt only from eq. 21)."""
    matching_position: bool = False
    """Ours: the current RoIs' side of eq. 7 also carries a position, the positional MLP of the history side
    applied to the (detached) mono prior, so that the similarity can compare where objects are, not only how
    they look (matching = motion3d only). False = the paper's O_t (appearance only)."""
    matching_distance: bool = False
    """Ours: eq. 7's similarity minus a learnt weight times the BEV distance (m) between each current RoI's (detached)
    mono prior and each aligned previous centre, a tracker's centre-distance cost (CenterPoint), which
    `matching_position`'s embedding would have to learn from dot products. False = the paper."""
    stereo_depth_loss_weight: float = 0.0
    """Ours: weight of a direct loss on the stereo depth (relative L1 to the matched GT object's camera depth).
    0 = the paper."""
    gate_loss_weight: float = 0.0
    """Ours: weight of a binary cross-entropy on the gate's confidence c (eq. 20), the target being whether the
    stereo depth is closer to the RoI's GT object depth than the mono prior's (RoIs with history and a GT box).
    0 = the paper (the gate learns only through the detection loss)."""
    motion_compensation: bool = False
    """Ours: move the previous centres by their predicted velocity x dt before eq. 3/9 and warp with the matched
    object's motion in eq. 14. False = the paper's static-world alignment."""
    motion_velocity: Literal["predicted", "track", "oracle"] = "predicted"
    """Ours (with `motion_compensation`): the previous objects' velocity the compensation follows: `predicted`
    (decoded), `track` (`model.track_velocity`'s estimate; predicted without history) or `oracle` (upper bound: the GT
    object's; needs GT 2D boxes). MASM and the gate keep the predicted one (docs/experiments/motion.md)."""
    oracle_velocity_noise: float = 0.0
    """Ours (upper bound, with `motion_velocity = oracle`): Gaussian noise (m/s, each component) added to the GT
    velocities, to measure how accurate a velocity the compensation needs."""
    heading_flip: bool = False
    """Ours: a direction classifier beside the sin / cos yaw regression (FCOS3D / PGD's `dir_cls`), as that L1 can learn
    the axis and not the direction: per layer a logit "backwards" (BCE on matched queries, regression detached) turns
    the decoded heading by pi. False = the paper's head (docs/experiments/orientation.md)."""
    roi_heading_loss_weight: float = 0.0
    """Ours: > 0 adds a head on each RoI's 7x7 features regressing the allocentric heading (to the camera ray), trained
    with this weight on 1 - cos(error) on RoIs overlapping a GT box with a front and back; the decoder's heading is
    turned by pi where it points away from it (`smv2d.model.roi_heading`). 0 = the paper's head."""
    allocentric_yaw: bool = False
    """Ours: the head's sin / cos regress the heading relative to the ray from the ego origin to the box centre (the
    allocentric angle of SMOKE / FCOS3D / MonoFlex, which the appearance alone determines), turned into the ego-frame
    yaw by the ray's azimuth. False = the paper's head (the ego-frame heading)."""
    stereo_roi_pooling: bool = False
    """Ours: average the regulariser's depth logits over the RoI's pixels before the readout (one depth distribution per
    RoI, the product of the pixels' likelihoods), so that background pixels, matching no depth, do not pull it to the
    window's centre. False = the paper's per-pixel argmax averaged over the RoI."""
    stereo_min_window: float = 0.0
    """Ours: minimum width (m) of the search window of eq. 13 (alpha is widened where alpha d - d / alpha is
    smaller). 0 = the paper's [d / alpha, alpha d]."""
    stereo_pixels: bool = False
    """Ours: a second cost-volume channel from the input pixels (RoIAlign of the image at stride 1, each RoI
    normalised to zero mean and unit variance), beside the paper's learned-feature cost: the stride-8/16
    features are too coarse for the few pixels of parallax of a distant object. False = the paper."""
    stereo_window: Literal["prior", "prior+mono"] = "prior"
    """Ours: the eq. 13 search window spans [min(d, d_mono) / alpha, max(d, d_mono) alpha], the eq. 12 prior d
    and the mono branch's depth d_mono, so that the sweep can refine the mono prior where the temporal prior is
    off (a wrong match, a mispredicted previous box). `prior` = the paper's [d / alpha, alpha d]."""
    gate_stereo_confidence: bool = False
    """Ours (fusion = statistic): the gate MLP also reads the stereo depth distribution, detached (peak probability,
    normalised entropy, the window's log-width, the stereo / mono log-depth disagreement), as eq. 17-19 describe the
    match, not whether the sweep found a depth. False = the paper's five inputs."""
    gate_motion: bool = False
    """Ours (fusion = statistic): the gate MLP also reads the matched previous object's predicted speed (log(1 + |v|), v
    in m/s, detached): two-frame stereo cannot tell an object's depth from its own motion along the epipolar line.
    False = the paper's inputs (docs/experiments/motion.md)."""
    moving_head_loss_weight: float = 0.0
    """Ours: > 0 adds a head classifying each RoI's object as moving (BCE with this weight on GT speed > 0.5 m/s, RoIs
    overlapping a GT box) from its detached mono embedding, mono position and displacement from the matched previous
    centre over dt (`smv2d.model.moving_head`); the gate reads it. 0 = the paper (docs/experiments/motion.md)."""
    moving_head_roi_features: bool = False
    """Ours (with `moving_head_loss_weight` > 0): the moving head also reads the RoI's 7x7 features through a small
    conv branch, whose gradient trains the image stage (which way an object faces against its lane). False = the
    head reads the detached embedding, position and displacement only."""
    moving_head_sweep: bool = False
    """Ours (with `moving_head_loss_weight` > 0): the moving head also reads the sweep's static-world evidence,
    detached, for matched RoIs: the ZNCC at the eq. 12 prior's hypothesis and its best in the window, where that lies,
    log(prior / mono), log(stereo / mono), the ray azimuth's sin / cos. False = without (docs/experiments/motion.md)."""
    oracle_moving: bool = False
    """Ours (upper bound, with `moving_head_loss_weight` > 0): the moving head's call replaced by the RoI's GT object's
    motion (speed > 0.5 m/s; the head's call where it has no GT box), for what a perfect classifier would give
    `stereo_static_only` and the gate. Needs GT 2D boxes (train and val)."""
    stereo_static_only: bool = False
    """Ours (needs `moving_head_loss_weight` > 0): RoIs the moving head calls moving (`moving_threshold`) get no stereo
    history and keep the mono prior (eq. 20's second case), as eq. 14's ego-only warp assumes a static world. False =
    the paper: every matched RoI gets the sweep (docs/experiments/motion.md)."""
    moving_threshold: float = 0.5
    """Ours (with `stereo_static_only`): the moving head's probability above which a RoI is called moving (and keeps the
    mono prior). Lower: fewer moving objects pass to the sweep, more static ones lose it."""
    stereo_isolated: bool = False
    """Ours: the stereo branch trains on its own losses (c: `gate_loss_weight`, the sweep: `stereo_depth_loss_weight`,
    the matching: `matching_loss_weight`); MASM, RTSM and the gate read detached RoI features, eq. 16 passes the
    detection gradient to the mono prior only. False = end to end (docs/experiments/isolated-branch.md)."""
    track_velocity: bool = False
    """Ours: a tracker's velocity for the queries: each RoI with history keeps its centre's displacement from its match
    over dt (ego motion removed, alpha-beta smoothed, alpha = 0.5); the query reads that of its match n* and its offset
    from n* (zero-initialised MLP, detached). False = the paper, one frame (docs/experiments/motion.md)."""
    stereo_cosine_cost: bool = False
    """Ours: the learned-feature cost is the cosine similarity of the reference and sampled source features (unit length
    per pixel) instead of their inner product / sqrt(C), which the features' magnitude and the samples inside the source
    RoI dominate. False = the paper's inner product (docs/experiments/stereo-ladder.md)."""
    stereo_zncc_logits: bool = False
    """Ours (with `stereo_pixels`): add the RoI's photometric zero-mean normalised cross-correlation at each hypothesis,
    times a learnt temperature (20 at the start), to the depth logits: a skip, so the sweep's evidence reaches the
    readout before the 3D CNN learns to pass it on. False = the paper (the regulariser alone)."""
    stereo_zncc_only: bool = False
    """Ours (with `stereo_zncc_logits`): no learnt regulariser; the depth logits are the photometric ZNCC times its
    learnt temperature (a plane sweep), as the regulariser's logits can saturate at one end of the window, where no
    gradient moves them. False = `stereo_regularizer` (docs/experiments/stereo-ladder.md)."""
    stereo_zncc_image: int = 0
    """Ours (with `stereo_zncc_logits`): > 0 = the ZNCC compares a g x g grid sampled from the full current and previous
    images (warped per hypothesis) instead of the r x r RoI crops: finer for objects a few pixels tall, and samples
    leaving the previous RoI read the image, not zeros. 0 = the crops."""
    stereo_lift: Literal["center", "mono"] = "center"
    """Eq. 15 lifts the stereo depth at the RoI centre (`center`, the paper) or at the mono branch's (u, v)
    (`mono`, ours: truncated boxes' centres are not the object's)."""
    oracle_matching: bool = False
    """Ours (upper bound): A_t from GT track identities instead of MASM (needs GT 2D boxes: train and val)."""
    oracle_prior_noise: float = -1.0
    """Ours (upper bound): when >= 0, the eq. 12 prior depth of each GT-matched RoI is its GT camera depth times (1 +
    noise x N(0, 1)); < 0 = off."""

    def __post_init__(self):
        positive = (
            "fpn_channels",
            "embed_dims",
            "max_proposals_per_view",
            "rpn_post_nms_top_n",
            "box_batch_size_per_image",
            "box_head_dims",
            "roi_size",
            "num_fixed_queries",
            "attn_top_k",
            "sinkhorn_iters",
            "decoder_prev_rois",
            "gate_hidden_dims",
            "decoder_layers",
            "num_heads",
            "ffn_dims",
            "pe_depth_bins",
            "max_boxes_per_sample",
        )
        for name in positive:
            _require(getattr(self, name) > 0, f"model.{name}", f"{getattr(self, name)} must be > 0")
        _require(
            self.feature_stride in (4, 8, 16, 32),
            "model.feature_stride",
            f"{self.feature_stride} is not an FPN stride; valid: 4, 8, 16, 32",
        )
        _require(
            set(self.fpn_strides) <= {4, 8, 16, 32} and len(set(self.fpn_strides)) == len(self.fpn_strides),
            "model.fpn_strides",
            f"{list(self.fpn_strides)} must be distinct FPN strides out of 4, 8, 16, 32",
        )
        _require(
            self.feature_stride in self.fpn_strides,
            "model.fpn_strides",
            f"{list(self.fpn_strides)} must contain model.feature_stride ({self.feature_stride})",
        )
        _require(
            set(self.detector_strides) <= {4, 8, 16, 32, 64}
            and len(set(self.detector_strides)) == len(self.detector_strides)
            and (64 not in self.detector_strides or 32 in self.detector_strides)
            and any(s < 64 for s in self.detector_strides),
            "model.detector_strides",
            f"{list(self.detector_strides)} must be distinct FPN strides out of 4, 8, 16, 32, 64, at least one "
            "below 64 (the box head's) and 64 only with 32 (it is max-pooled from it), e.g. [4, 8, 16, 32, 64]",
        )
        _require(0 <= self.frozen_stages <= 4, "model.frozen_stages", f"{self.frozen_stages} must be in 0..4")
        _require(
            self.feature_cache_mb >= 0, "model.feature_cache_mb", f"{self.feature_cache_mb} must be >= 0 (0 = off)"
        )
        _require(
            self.feature_cache_mb == 0 or self.freeze_image_stage,
            "model.feature_cache_mb",
            f"{self.feature_cache_mb} needs model.freeze_image_stage = true (a training image stage changes its "
            "features every step); set it to 0",
        )
        _require(
            not self.freeze_detector2d or (self.freeze_image_stage and self.detector != "oracle"),
            "model.freeze_detector2d",
            f"true needs model.freeze_image_stage = true and a learned model.detector (faster_rcnn, yolox; "
            f"got {self.detector!r}): the detector is frozen inside a frozen image stage",
        )
        _require(
            not self.feature_cache_dir or self.freeze_image_stage,
            "model.feature_cache_dir",
            f"{self.feature_cache_dir!r} needs model.freeze_image_stage = true (a training image stage changes its "
            'features every step); set it to ""',
        )
        _require(
            len(self.rpn_anchor_scales) > 0 and all(k > 0 for k in self.rpn_anchor_scales),
            "model.rpn_anchor_scales",
            f"{list(self.rpn_anchor_scales)} must be one or more positive multiples of the stride, e.g. [8]",
        )
        _require(
            self.stereo_depths >= 2, "model.stereo_depths", f"{self.stereo_depths} must be >= 2 (eq. 13 divides by D-1)"
        )
        for name in (
            "matching_loss_weight",
            "stereo_depth_loss_weight",
            "gate_loss_weight",
            "stereo_min_window",
            "stereo_prior_weight",
        ):
            _require(getattr(self, name) >= 0.0, f"model.{name}", f"{getattr(self, name)} must be >= 0")
        _require(
            self.oracle_prior_noise < 0.0 or self.oracle_prior_noise <= 0.5,
            "model.oracle_prior_noise",
            f"{self.oracle_prior_noise}: use a relative noise in [0, 0.5], or < 0 to switch the oracle off",
        )
        _require(
            not self.stereo_zncc_only or (self.stereo_pixels and self.stereo_zncc_logits),
            "model.stereo_zncc_only",
            "true needs model.stereo_pixels = true and model.stereo_zncc_logits = true (the ZNCC is then the only cost)",
        )
        _require(
            self.motion_velocity == "predicted" or self.motion_compensation,
            "model.motion_velocity",
            f"{self.motion_velocity!r} is read by the motion compensation only: set model.motion_compensation = true "
            "(or leave motion_velocity = 'predicted')",
        )
        _require(
            self.roi_heading_loss_weight >= 0.0,
            "model.roi_heading_loss_weight",
            f"{self.roi_heading_loss_weight} must be >= 0 (0 switches the RoI heading head off)",
        )
        _require(
            self.moving_head_loss_weight >= 0.0,
            "model.moving_head_loss_weight",
            f"{self.moving_head_loss_weight} must be >= 0 (0 switches the moving head off)",
        )
        _require(
            not self.moving_head_roi_features or self.moving_head_loss_weight > 0,
            "model.moving_head_roi_features",
            "true needs model.moving_head_loss_weight > 0 (it is an input of the moving head)",
        )
        _require(
            not self.moving_head_sweep or self.moving_head_loss_weight > 0,
            "model.moving_head_sweep",
            "true needs model.moving_head_loss_weight > 0 (it is an input of the moving head)",
        )
        _require(
            not self.oracle_moving or self.moving_head_loss_weight > 0,
            "model.oracle_moving",
            "true needs model.moving_head_loss_weight > 0 (the oracle replaces the moving head's call)",
        )
        _require(
            not self.stereo_isolated or self.gate_loss_weight > 0,
            "model.stereo_isolated",
            "true needs model.gate_loss_weight > 0 (nothing else would train the gate's c)",
        )
        _require(
            0.0 < self.moving_threshold < 1.0,
            "model.moving_threshold",
            f"{self.moving_threshold} must be a probability strictly between 0 and 1",
        )
        _require(
            not self.stereo_static_only or self.moving_head_loss_weight > 0,
            "model.stereo_static_only",
            "true needs model.moving_head_loss_weight > 0 (the moving head says which RoIs move)",
        )
        _require(
            self.oracle_velocity_noise >= 0.0,
            "model.oracle_velocity_noise",
            f"{self.oracle_velocity_noise} must be >= 0 (m/s)",
        )
        _require(
            self.stereo_zncc_image >= 0, "model.stereo_zncc_image", f"{self.stereo_zncc_image} must be >= 0 (0 = off)"
        )
        _require(
            not self.stereo_zncc_image or (self.stereo_pixels and self.stereo_zncc_logits),
            "model.stereo_zncc_image",
            f"{self.stereo_zncc_image} needs model.stereo_pixels = true and model.stereo_zncc_logits = true "
            "(it replaces the crops' ZNCC)",
        )
        _require(
            self.stereo_alpha > 1.0, "model.stereo_alpha", f"{self.stereo_alpha} must be > 1 so that d/alpha < alpha*d"
        )
        _require(
            self.embed_dims == self.fpn_channels,
            "model.embed_dims",
            f"{self.embed_dims} must equal model.fpn_channels ({self.fpn_channels}): RoI tokens feed the decoder directly",
        )
        _require(
            self.embed_dims % self.num_heads == 0,
            "model.num_heads",
            f"embed_dims {self.embed_dims} is not divisible by num_heads {self.num_heads}",
        )
        for name in (
            "oracle_jitter",
            "oracle_drop",
            "proposal_score_thr",
            "proposal_nms_iou",
            "gt_complement_iou",
            "dropout",
        ):
            _require(0.0 <= getattr(self, name) <= 1.0, f"model.{name}", f"{getattr(self, name)} must be in [0, 1]")
        _require(0.0 < self.eps < 1.0, "model.eps", f"{self.eps} must be in (0, 1)")
        _require(
            0.0 < self.pe_depth_range[0] < self.pe_depth_range[1],
            "model.pe_depth_range",
            f"{list(self.pe_depth_range)} must be increasing and positive",
        )
        _require(
            len(self.code_weights) == 10,
            "model.code_weights",
            f"has {len(self.code_weights)} values; the box code has 10 (cx, cy, log w, log l, cz, log h, sin, cos, vx, vy)",
        )


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation schedule and bookkeeping of `smv2d train`."""

    epochs: int = 72
    """Training epochs (paper: 72 for the main tables, 24 for the ablations, 6 on AV2)."""
    max_iters: int = 0
    """Stop after this many iterations if > 0 (overrides epochs; for smoke runs and benchmarks)."""
    batch_size: int = 1
    """Samples per GPU (the released code streams scenes with batch 1 per GPU)."""
    mode: Literal["stream", "pair"] = "stream"
    """`stream`: scenes in order with the previous-frame memory; `pair`: shuffled samples, previous frame under no_grad."""
    stream_scenes: int = 1
    """Stream mode: scenes each process streams at once. 1: one after another (the released code, one per GPU). > 1
    (ours, speed on one process): that many interleaved one frame each, each reading its scene's memory and starting at
    a random frame per epoch; unlike pair mode, no frame runs twice."""
    previous_history: bool = False
    """Pair mode (ours): the previous frame is itself run with the memory of its own previous frame (t-2, run
    without history), so the memory the trained frame reads comes from the same kind of pass as when streaming
    at eval; costs a third no-grad frame per sample. False: the previous frame is run without history."""
    detector_pretrain_iters: int = 0
    """Ours (the analogue of the paper's nuImages-pretrained detector, for a detector trained from scratch): the
    first this many iterations train backbone + FPN + the 2D detector on the 2D losses alone (the 3D stage is not
    run), after which eq. 21's joint loss trains everything on the detector's proposals. 0 = joint from the start."""
    lr: float = 2e-4
    """AdamW learning rate."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    backbone_lr_mult: float = 0.25
    """Learning-rate multiplier of the image backbone."""
    warmup_iters: int = 500
    """Linear warm-up iterations."""
    warmup_ratio: float = 0.3333333333333333
    """Warm-up starts at this fraction of lr."""
    min_lr_ratio: float = 1e-3
    """Cosine schedule ends at this fraction of lr."""
    grad_clip: float = 20.0
    """Gradient-norm clipping threshold (0 disables)."""
    amp: bool = True
    """Mixed precision on CUDA (ignored on CPU)."""
    seed: int = 0
    """Base random seed (each rank adds its rank)."""
    checkpoint_interval: int = 1000
    """Write a numbered checkpoint every this many iterations (latest.pth is always kept current)."""
    keep_checkpoints: int = 3
    """Keep only the newest this many numbered checkpoints (mmdet's max_keep_ckpts); 0 keeps all."""
    log_interval: int = 10
    """Write a metrics line to the JSONL log every this many iterations."""

    def __post_init__(self):
        _require(self.epochs > 0 or self.max_iters > 0, "train.epochs", "set epochs > 0 or train.max_iters > 0")
        for name in ("batch_size", "checkpoint_interval", "log_interval"):
            _require(getattr(self, name) > 0, f"train.{name}", f"{getattr(self, name)} must be > 0")
        for name in (
            "keep_checkpoints",
            "epochs",
            "max_iters",
            "warmup_iters",
            "detector_pretrain_iters",
            "lr",
            "weight_decay",
            "backbone_lr_mult",
            "grad_clip",
        ):
            _require(getattr(self, name) >= 0, f"train.{name}", f"{getattr(self, name)} must be >= 0")
        _require(self.stream_scenes >= 1, "train.stream_scenes", f"{self.stream_scenes} must be >= 1")
        _require(
            self.stream_scenes == 1 or self.mode == "stream",
            "train.stream_scenes",
            f"{self.stream_scenes} applies to train.mode = stream only (pair mode shuffles single samples): "
            "set train.stream_scenes = 1 with train.mode = pair",
        )
        _require(
            not self.previous_history or self.mode == "pair",
            "train.previous_history",
            "only applies to train.mode = pair (streaming already carries the memory of the frame before)",
        )
        for name in ("warmup_ratio", "min_lr_ratio"):
            _require(0.0 <= getattr(self, name) <= 1.0, f"train.{name}", f"{getattr(self, name)} must be in [0, 1]")


@dataclass(frozen=True)
class EvalConfig:
    """Inference and the official evaluators of `smv2d eval`."""

    score_threshold: float = 0.0
    """Detections below this score are not written to the results file."""
    box_velocity: Literal["head", "tracker"] = "head"
    """The boxes' velocity: `head` = the 3D head's regression (the paper's); `tracker` (ours) = a constant-velocity
    Kalman tracker over the boxes of each scene (smv2d/engine/box_tracker.py, AB3DMOT's step), its velocity where
    significant, the head's elsewhere (docs/experiments/motion.md)."""
    nuscenes_eval_config: str = "detection_cvpr_2019"
    """nuScenes detection config name passed to the devkit's config_factory."""
    av2_max_range: float = 150.0
    """AV2 evaluation range in metres (paper: 150 m)."""
    av2_n_jobs: int = 1
    """Processes of av2's evaluate (1 is fastest for small evals)."""

    def __post_init__(self):
        _require(self.av2_max_range > 0, "eval.av2_max_range", f"{self.av2_max_range} must be > 0")
        _require(self.av2_n_jobs >= 1, "eval.av2_n_jobs", f"{self.av2_n_jobs} must be >= 1")


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment: data + model + train + eval."""

    name: str = "stereomv2d-s-r50"
    """Experiment name; the default work dir is work_dirs/<name>/."""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self):
        _require(
            bool(self.name) and all(c.isalnum() or c in "-_." for c in self.name),
            "name",
            f"{self.name!r} must be non-empty and use only letters, digits, '-', '_' and '.' (it names the work dir)",
        )


BOOKKEEPING: frozenset[tuple[str, str]] = frozenset(
    {
        ("train", "log_interval"),
        ("train", "checkpoint_interval"),
        ("train", "keep_checkpoints"),
        ("data", "num_workers"),
        ("data", "image_cache_mb"),
        ("model", "feature_cache_mb"),
        ("model", "feature_cache_dir"),
    }
)
"""(section, field)s that do not change what is trained: free to differ on a resume, left out of a run's hash."""

SECTIONS: dict[str, type] = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "eval": EvalConfig}


NEGATIVE_RESULTS = "docs/experiments/negative-results.md"

RETIRED_FIELDS: dict[str, tuple[object, str]] = {
    "model.query_reference_source": (False, "the query content read whether its reference was the sweep's: no effect"),
    "model.gate_context": (False, "the gate read the ray azimuth, mono range and sweep parallax: no effect on mAP"),
    "model.reference_dropout": (0.0, "training RoIs kept the mono reference with this probability: no effect"),
    "model.isolated_mono_gradient": ("all", "mono_rois: the mono prior's gradient from RoIs without history: worse"),
}
"""Switches measured to do nothing or worse and removed (ours): key -> (the value that is today's behaviour, what was
measured). A config or checkpoint that sets one to that value loads (the key is dropped); any other value is an
error that names the field and its entry in docs/experiments/negative-results.md."""

RETIRED_VALUES: dict[str, dict[object, str]] = {
    "model.stereo_depth_readout": {
        "peak": "a local soft-argmax over the argmax hypothesis: worse than the expectation"
    },
}
"""Values of a kept field retired the same way: key -> {value: what was measured}."""


def retired_message(key: str, value: object = None) -> str:
    """The one-line error for a retired field (or a retired value of a field)."""
    if key in RETIRED_VALUES and value in RETIRED_VALUES[key]:
        anchor = f"{key.split('.')[-1]}-{value}"
        return f"{key} = {value!r} was retired ({RETIRED_VALUES[key][value]}); see {NEGATIVE_RESULTS}#{anchor}"
    keep, what = RETIRED_FIELDS[key]
    return (
        f"{key} was retired ({what}); remove it (today's behaviour is {keep!r}); see "
        f"{NEGATIVE_RESULTS}#{key.split('.')[-1]}"
    )


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a config dataclass (empty when the source is unavailable)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs
