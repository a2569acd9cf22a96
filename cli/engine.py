"""`smv2d train | eval | ablate | bench | viz`."""

from __future__ import annotations

from smv2d.cli.common import not_built


def train() -> None:
    """Train a preset or config file (AdamW, warm-up + cosine, checkpoints, resume, torchrun)."""
    not_built("train", 5, "training")


def evaluate() -> None:
    """Evaluate a checkpoint with the official nuScenes / AV2 evaluators."""
    not_built("eval", 5, "evaluation")


def ablate() -> None:
    """Run an ablation spec (paper Tables IV-VIII) and write its report."""
    not_built("ablate", 6, "the ablation runner")


def bench() -> None:
    """Measure speed and memory, per module, and RoI-level against dense stereo."""
    not_built("bench", 7, "benchmarking")


def viz() -> None:
    """Render camera views, BEV, query locations and training curves for a checkpoint."""
    not_built("viz", 8, "visualisation")
