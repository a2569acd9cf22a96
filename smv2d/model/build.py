"""Build StereoMV2D from an ExperimentConfig: the config stays outside the model."""

from __future__ import annotations

import warnings
from pathlib import Path

from smv2d.config.schema import ExperimentConfig
from smv2d.data.classes import class_names
from smv2d.model.backbone import build_backbone
from smv2d.model.decoder import SparseDecoder
from smv2d.model.detector2d import build_detector2d, detector_strides
from smv2d.model.gating import ConfidenceGate
from smv2d.model.head import DetectionHead, DetectionLoss
from smv2d.model.masm import MotionAwareSoftMatching
from smv2d.model.mono_query import MonoQueryGenerator
from smv2d.model.moving_head import MovingHead
from smv2d.model.oracles import OracleMatching, OracleMovingHead, OraclePriorStereo
from smv2d.model.queries import build_query_generator
from smv2d.model.roi_features import RoIFeatures, RoIPositionEmbedding
from smv2d.model.roi_heading import SYMMETRIC_CLASSES, RoIHeading
from smv2d.model.rtsm import RoITemporalStereo, StereoConfig
from smv2d.model.stereomv2d import LossWeights, ModelOptions, StereoMV2D
from smv2d.utils.feature_store import FeatureStore


def image_strides(m, detector: str | None = None) -> list[int]:
    """The FPN levels the image stage builds: those the 3D stage reads and those ``detector`` (default
    ``m.detector``) reads."""
    return sorted(set(m.fpn_strides) | set(detector_strides(m, detector)))


def build_model(cfg: ExperimentConfig, levels_of: str | None = None) -> StereoMV2D:
    """The network for ``cfg``; its classes are the class set of the dataset's format (nuScenes 10, AV2 26).
    ``levels_of``: build the image stage with the FPN levels of this detector instead of ``cfg.model.detector``'s
    (an evaluation that swaps a checkpoint's detector for the oracle keeps the features it was trained on)."""
    from smv2d.data.factory import dataset_format

    m, pcr = cfg.model, cfg.data.point_cloud_range
    names = class_names(dataset_format(cfg.data.dataset))
    _warn_about_starting_weights(m)
    C, D = m.fpn_channels, m.embed_dims
    # built in this order: each module's initialisation draws from the RNG in turn
    backbone = build_backbone(m, strides=image_strides(m, levels_of))
    detector2d = build_detector2d(m, len(names), cfg.data.image_size)
    position_embedding = RoIPositionEmbedding(C, m.pe_depth_bins, m.pe_depth_range, pcr, m.roi_size)
    roi_features = RoIFeatures(m.roi_size, m.feature_stride, position_embedding)
    mono_generator = MonoQueryGenerator(C, m.roi_size, hidden_dims=4 * D, embed_dims=D)
    masm, rtsm, gate = temporal_stereo_modules(m, pcr)
    decoder = SparseDecoder(D, m.decoder_layers, m.num_heads, m.ffn_dims, m.dropout, m.decoder_project_once)
    head = DetectionHead(D, len(names), m.decoder_layers, pcr, heading_flip=m.heading_flip,
                         allocentric_yaw=m.allocentric_yaw)  # fmt: skip
    loss = DetectionLoss(len(names), m.code_weights, m.loss_cls3d_weight, m.loss_reg3d_weight, pcr)
    roi_heading, moving_head = heads_of_ours(m)
    queries = build_query_generator(m.query, D, m.num_fixed_queries, pcr, isolated=m.stereo_isolated)
    modules = (backbone, detector2d, roi_features, mono_generator, masm, rtsm, gate, queries, decoder, head, loss)
    store = feature_store(cfg) if m.feature_cache_dir else None
    options = model_options(m, names)
    return StereoMV2D(*modules, options, roi_heading=roi_heading, moving_head=moving_head, feature_store=store)


def _warn_about_starting_weights(m) -> None:
    if m.frozen_bn and not m.pretrained:
        warnings.warn(
            "model.frozen_bn = true without model.pretrained: frozen BatchNorm with default statistics is an identity, "
            "so the backbone trains without normalisation; set model.frozen_bn = false to train from scratch",
            stacklevel=3,
        )
    if m.freeze_image_stage and not m.pretrained:
        warnings.warn(
            "model.freeze_image_stage = true without model.pretrained: the 3D stage trains on the features of a "
            "randomly initialised backbone",
            stacklevel=3,
        )


def temporal_stereo_modules(m, pcr) -> tuple[MotionAwareSoftMatching, RoITemporalStereo, ConfidenceGate]:
    """MASM, RTSM and the gate of a ``ModelConfig`` (or the oracles it asks for, in their place)."""
    C, D = m.fpn_channels, m.embed_dims
    matching = OracleMatching if m.oracle_matching else MotionAwareSoftMatching
    masm = matching(C, D, m.matching, m.sinkhorn_iters, m.sinkhorn_mode, m.motion_compensation, pcr,
                    m.matching_position, m.matching_distance)  # fmt: skip
    stereo = stereo_config(m)
    if m.oracle_prior_noise >= 0:
        rtsm = OraclePriorStereo(m.roi_size, stereo, m.oracle_prior_noise)
    else:
        rtsm = RoITemporalStereo(m.roi_size, stereo)
    gate = ConfidenceGate(C, D, m.fusion, m.gate_hidden_dims, m.attn_top_k, m.eps, m.gate_clamp, m.detach_matching,
                          m.gate_stereo_confidence, m.gate_motion, moving=m.moving_head_loss_weight > 0)  # fmt: skip
    return masm, rtsm, gate


def heads_of_ours(m) -> tuple[RoIHeading | None, MovingHead | None]:
    """Ours: the RoI heading head and the moving head (or its oracle), where their losses are on."""
    roi_heading = RoIHeading(m.fpn_channels, m.roi_size) if m.roi_heading_loss_weight > 0 else None
    if m.moving_head_loss_weight <= 0:
        return roi_heading, None
    head = OracleMovingHead if m.oracle_moving else MovingHead
    roi_channels = m.fpn_channels if m.moving_head_roi_features else 0
    return roi_heading, head(m.embed_dims, roi_channels=roi_channels, roi_size=m.roi_size, sweep=m.moving_head_sweep)


def model_options(m, names) -> ModelOptions:
    """The model's settings that are not modules."""
    weights = LossWeights(matching=m.matching_loss_weight, stereo_depth=m.stereo_depth_loss_weight,
                          gate=m.gate_loss_weight, roi_heading=m.roi_heading_loss_weight,
                          moving=m.moving_head_loss_weight)  # fmt: skip
    return ModelOptions(
        proposal_cfg=m, decoder_frames=m.decoder_frames, decoder_prev_rois=m.decoder_prev_rois,
        feature_stride=m.feature_stride, max_boxes=m.max_boxes_per_sample,
        detach_matching=m.detach_matching, losses=weights, stereo_isolated=m.stereo_isolated,
        stereo_static_only=m.stereo_static_only, moving_threshold=m.moving_threshold,
        track_velocity=m.track_velocity, motion_velocity=m.motion_velocity,
        oracle_velocity_noise=m.oracle_velocity_noise, freeze_image_stage=m.freeze_image_stage,
        freeze_detector2d=m.freeze_detector2d, box_score=m.box_score,
        feature_cache_mb=m.feature_cache_mb,
        symmetric_labels=tuple(i for i, n in enumerate(names) if n.lower() in SYMMETRIC_CLASSES),
    )  # fmt: skip


def stereo_config(m) -> StereoConfig:
    """RTSM's settings from a ``ModelConfig``."""
    return StereoConfig(
        depths=m.stereo_depths,
        alpha=m.stereo_alpha,
        region=m.stereo_region,
        regularizer=m.stereo_regularizer,
        readout=m.stereo_depth_readout,
        prior=m.stereo_prior,
        eps=m.eps,
        prior_validity=m.prior_validity,
        min_window=m.stereo_min_window,
        lift=m.stereo_lift,
        pixels=m.stereo_pixels,
        roi_pooling=m.stereo_roi_pooling,
        window=m.stereo_window,
        zncc_logits=m.stereo_zncc_logits,
        cosine_cost=m.stereo_cosine_cost,
        zncc_only=m.stereo_zncc_only,
        zncc_image=m.stereo_zncc_image,
        correlate_first=m.stereo_correlate_first,
        prior_weight=m.stereo_prior_weight,
        sweep=m.stereo_sweep,
    )


def feature_store(cfg: ExperimentConfig) -> FeatureStore:
    """The on-disk store of ``model.feature_cache_dir`` (ours, speed), identified besides the image stage's weights by
    what else its features depend on: the images (dataset, its world, input size and crop) and the levels built."""
    from smv2d.data.factory import SYNTHETIC, world_config
    from smv2d.data.synth.world import GENERATOR_VERSION, world_identity

    d, m = cfg.data, cfg.model
    images: dict = {"dataset": d.dataset, "image_size": list(d.image_size), "crop_bottom": d.crop_bottom}
    if d.dataset in SYNTHETIC:
        images["world"] = {"generator_version": GENERATOR_VERSION, **world_identity(world_config(d))}
    else:
        images.update(dataroot=str(Path(d.dataroot).resolve()), version=d.version)
    network = {
        "backbone": m.backbone,
        "backbone_dcn": m.backbone_dcn,
        "fpn_channels": m.fpn_channels,
        "strides": image_strides(m),
        "image_bf16": m.image_bf16,
    }
    return FeatureStore(m.feature_cache_dir, {"images": images, "network": network})
