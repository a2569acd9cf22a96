"""How much of a score's spread comes from the validation split itself (ours; issue: noise honesty).

Seed noise (the same configuration trained with other seeds) mixes two sources: the training run and the
finite validation split it is scored on. This module measures the second alone, for one results file: the
devkit's ``DetectionEval`` scores random halves of the split's samples (no retraining). For a score that
averages over samples, the spread of half-split scores around the full-split score equals the sampling
spread of the full-split score (a half drawn without replacement from N samples has variance
(s^2 / (N/2)) (1 - 1/2) = s^2 / N); mAP is not exactly an average, so read it as an estimate. Frames of one
scene share their objects, so samples are not independent: the estimate is a lower bound on the split's
noise.
"""

from __future__ import annotations

import contextlib
import io
import statistics
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def split_half_noise(
    results_path: str | Path,
    nusc,
    eval_set: str,
    rounds: int = 50,
    seed: int = 0,
    config_name: str = "detection_cvpr_2019",
) -> dict[str, Any]:
    """nuScenes: mAP / NDS of ``rounds`` random halves of ``eval_set``'s samples (seeded). -> the full-split
    scores, the halves' standard deviations (the split's noise estimate) and the number of samples."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.evaluate import DetectionEval

    if rounds < 2:
        raise ValueError(f"rounds = {rounds}: at least 2 halves are needed for a standard deviation")
    with (
        tempfile.TemporaryDirectory() as out,
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        evaluator = DetectionEval(
            nusc,
            config=config_factory(config_name),
            result_path=str(results_path),
            eval_set=eval_set,
            output_dir=out,
            verbose=False,
        )
        full, _ = evaluator.evaluate()
        gt_all, pred_all = evaluator.gt_boxes, evaluator.pred_boxes
        tokens = sorted(gt_all.sample_tokens)
        rng = np.random.default_rng(seed)
        maps, ndss = [], []
        for _ in range(rounds):
            half = rng.permutation(tokens)[: len(tokens) // 2]
            gt, pred = EvalBoxes(), EvalBoxes()
            for token in half:
                gt.add_boxes(token, gt_all[token])
                pred.add_boxes(token, pred_all[token])
            evaluator.gt_boxes, evaluator.pred_boxes, evaluator.sample_tokens = gt, pred, list(half)
            metrics, _ = evaluator.evaluate()
            maps.append(metrics.mean_ap)
            ndss.append(metrics.nd_score)
    return {
        "samples": len(tokens),
        "rounds": rounds,
        "mAP": full.mean_ap,
        "NDS": full.nd_score,
        "split std mAP": statistics.stdev(maps),
        "split std NDS": statistics.stdev(ndss),
    }
