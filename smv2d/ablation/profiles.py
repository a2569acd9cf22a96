"""Profiles scale a whole ablation without touching its rows: config = profile preset (or the spec's base)
+ profile overrides + row overrides, with the rows' image sizes scaled by the profile."""

from __future__ import annotations

import math
from dataclasses import dataclass

from smv2d.errors import ConfigError


@dataclass(frozen=True)
class Profile:
    name: str
    description: str
    preset: str | None
    """Preset that replaces the spec's base (None keeps the spec's base: the paper's S-R50)."""
    overrides: tuple[str, ...]
    """Applied after the preset, before the row's overrides."""
    image_scale: float = 1.0
    """Factor on every image size a row sets (rounded to multiples of 32), e.g. Table VIII's 704x256."""
    noise_seeds: tuple[int, ...] = ()
    """Seeds the base row is trained with to measure seed noise (empty: noise not measured)."""
    warm_start: tuple[str, ...] | None = None
    """Ours (protocol): overrides, on the profile's starting config, of one shared run (seed 0) whose backbone + FPN
    every row of a spec with ``warm_start = true`` (the default) starts from, frozen (``model.pretrained`` +
    ``model.freeze_image_stage``, with ``model.feature_cache_mb`` and the features on disk in the warm start's
    ``features/``, ``model.feature_cache_dir``, written by the first row that sees a sample and read by the later
    ones): the rows then train only the 3D stage, on the same features, as the paper's rows start from one
    pretrained backbone. None: every row trains its own image
    stage from scratch."""
    warm_start_preset: str | None = None
    """Ours (protocol): the preset the warm start is trained from (with the profile's and the user's overrides and
    ``warm_start``), e.g. ``synth-cpu-image``, the demo's image stage; None: the rows' starting config. A spec whose
    rows use several 2D detectors gets one warm start per detector (Table VIII), each row loading its own
    detector's, frozen with it."""
    fps_frames: int = 30
    """Ours (measurement): validation frames over which each row of a table with an FPS column is timed again once
    every row has run, with nothing else running (``runner.time_fps_alone``); 0: the evaluation's FPS only."""


WARM_START_CACHE_MB = 1024
"""``model.feature_cache_mb`` of a warm-started row: the default world's 180 training samples at the synthetic
profile's 352x128 take about 490 MB of FPN features (stride 8 and 16, 128 channels, 6 views)."""


# The small network of the smoke profile (seconds per row); the same sizes as the engine's tests.
_TINY = (
    "model.fpn_channels=32",
    "model.embed_dims=32",
    "model.num_heads=2",
    "model.ffn_dims=64",
    "model.decoder_layers=1",
    "model.pe_depth_bins=8",
    "model.max_proposals_per_view=10",
    "model.rpn_post_nms_top_n=50",
    "model.box_batch_size_per_image=32",
    "model.box_head_dims=64",
)

# Every row builds the FPN levels the trained 2D detectors read (stride 32, ResNet stage 4: also in the top-down
# path of the levels the 3D stage reads), so that one warm start's image stage loads into the rows of all five
# tables, Table VIII's included.
_ALL_LEVELS = "model.fpn_strides=[8, 16, 32]"

# Ours (speed): no dropout in the CPU profile's decoder. PyTorch's CPU attention takes its unfused path when the
# attention weights have dropout: 7.0x slower (1500 x 5280 queries x keys, 1 thread, forward + backward), and a
# fixed-1500 training iteration 1.9x slower (0.22 against 0.41 it/s, one thread). It changes every row's result,
# the warm start's too; the paper's 0.1 stays the default of `model.dropout`.
_NO_DROPOUT = "model.dropout=0.0"

PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
        Profile(
            "paper",
            "the paper's ablation protocol: nuScenes, R50, 1408x512, S-config, 24 epochs (GPUs)",
            None,
            ("train.epochs=24",),
        ),
        Profile(
            "synthetic",
            "CPU: the default synthetic world, make demo's network at 1/4 of the paper's sizes; one shared "
            "warm start per 2D detector (the demo's image stage synth-cpu-image: the detector alone, then with "
            "mono queries, 1260 iterations) whose image stage and detector every row loads frozen, then the "
            "demo's 3D stage (synth-cpu-stereo) for 720 iterations per row, no attention dropout (speed); every "
            "row a claim compares trained with three seeds",
            "synth-cpu-stereo",
            (
                "data.dataset=synth",
                "train.max_iters=720",
                "train.warmup_iters=100",
                "train.log_interval=20",
                "train.checkpoint_interval=200",
                "train.keep_checkpoints=1",
                _ALL_LEVELS,
                _NO_DROPOUT,
            ),
            image_scale=0.25,
            noise_seeds=(0, 1, 2),
            warm_start=(
                "train.max_iters=1260",
                "train.warmup_iters=100",
                "train.checkpoint_interval=500",
                "train.detector_pretrain_iters=540",  # as the demo's image stage: the 2D detector alone first
            ),
            warm_start_preset="synth-cpu-image",
        ),
        Profile(
            "smoke",
            "CI: the small synthetic world, a tiny network, a few iterations per row (numbers mean nothing)",
            "synth-cpu-stereo",
            (
                "data.dataset=synth",
                "data.synth_world=small",
                *_TINY,
                _ALL_LEVELS,
                "train.max_iters=4",
                "train.warmup_iters=2",
                "train.log_interval=1",
                "train.checkpoint_interval=4",
                "train.keep_checkpoints=1",
                "data.num_workers=0",
            ),
            image_scale=0.25,
            warm_start=("train.max_iters=4", "train.detector_pretrain_iters=2"),
            warm_start_preset="synth-cpu-image",
            fps_frames=2,
        ),
    )
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown profile {name!r}; valid profiles: {', '.join(PROFILES)}") from None


def scale_image_size(value: str, scale: float) -> str:
    """``"704x256"`` scaled and rounded (half up) to positive multiples of 32, the network's largest stride:
    at 1/4, 704x256 -> 192x64 and 1600x640 -> 416x160."""
    w, h = (int(v) for v in value.lower().split("x"))
    return "x".join(str(max(32, math.floor(v * scale / 32 + 0.5) * 32)) for v in (w, h))
