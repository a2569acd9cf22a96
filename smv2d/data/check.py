"""`smv2d data check`: read a split through its adapter and count what is there; the command then scores the ground
truth itself with the official evaluator (``engine.evaluate.official_scores``; a perfect score says loading, frames
and writers agree)."""

from __future__ import annotations

import numpy as np
import pandas as pd
from rich.progress import track

from smv2d.data.base import SceneDataset
from smv2d.data.sample import Detections, Frame


def read_split(ds: SceneDataset, progress: bool = True) -> tuple[pd.DataFrame, list[tuple[Frame, Detections]]]:
    """Per-class counts (boxes, observed boxes, 2D boxes; the dataset's class set) and the GT as perfect detections."""
    names = ds.classes
    boxes = np.zeros(len(names), dtype=int)
    valid = np.zeros(len(names), dtype=int)
    boxes2d = np.zeros(len(names), dtype=int)
    items = []
    for i in track(range(len(ds)), description="reading samples", disable=not progress, transient=True):
        sample = ds[i]
        gt = sample.gt
        np.add.at(boxes, gt.labels, 1)
        np.add.at(valid, gt.labels[gt.valid], 1)
        for index in gt.boxes2d_index:
            np.add.at(boxes2d, gt.labels[index], 1)
        items.append((sample.current, Detections.from_ground_truth(gt)))
    table = pd.DataFrame({"class": names, "boxes": boxes, "observed": valid, "2D boxes": boxes2d})
    return table, items


def check_images(frames: list[Frame], progress: bool = True) -> tuple[list[tuple[str, str]], list[str]]:
    """Decode every camera image of ``frames`` in full (as training would): ([(path, what is wrong)] for the
    missing, unreadable or truncated files and those whose size is no uniform rescale of their calibration
    record, [paths of uniformly rescaled copies, which are read as such])."""
    from PIL import Image

    from smv2d.data.loader import size_mismatch

    views = {cam.image_path: cam for frame in frames for cam in frame.cameras}
    bad, rescaled = [], []
    for path, cam in track(list(views.items()), description="decoding images", disable=not progress, transient=True):
        try:
            with Image.open(path) as im:
                im.load()
                size = im.size
        except FileNotFoundError:
            bad.append((path, "missing"))
            continue
        except Exception as e:  # PIL raises OSError, SyntaxError, ValueError ... for broken files
            bad.append((path, f"cannot be decoded ({type(e).__name__}: {e})"))
            continue
        if tuple(size) != tuple(cam.image_size):
            problem = size_mismatch(tuple(size), tuple(cam.image_size))
            if problem:
                bad.append((path, problem))
            else:
                rescaled.append(path)
    return bad, rescaled
