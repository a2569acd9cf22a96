"""The 2D stage's metrics with pycocotools (COCOeval, bbox): AP (IoU 0.5:0.95), AP50 and recall at IoU 0.5, per class
and by GT box height, of the detector's raw detections and of the proposals the 3D stage receives (after
``select_proposals``; no GT boxes added at evaluation).

- Heights, not COCO's areas: each box's ``area`` is set to its height squared, so COCOeval's area ranges select by
  height: < 8, 8-16, 16-32, >= 32 px in the network input (and all).
- GT boxes of the objects the 3D evaluators do not count (``GroundTruth.valid`` false: too few lidar points, heavily
  occluded) are COCO crowd regions (``iscrowd = 1``): a detection on one is neither a hit nor a false positive.
- class-aware: COCO's per-category evaluation (our class indices as categories); class-agnostic (``useCats = 0``):
  whether a box is found whatever its label, which is what the 3D stage needs (it classifies the RoI itself).
- Up to 100 detections per view (COCO's maxDets; the proposal rule keeps fewer).
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pandas as pd
import torch

HEIGHTS: dict[str, tuple[float, float]] = {
    "all": (0.0, math.inf),
    "<8": (0.0, 8.0),
    "8-16": (8.0, 16.0),
    "16-32": (16.0, 32.0),
    ">=32": (32.0, math.inf),
    ">=16": (16.0, math.inf),
}
"""Box-height ranges (px, lower bound included) the metrics are split by."""

STAGES = ("proposals", "detections")
"""What is scored: the 3D stage's proposals, and the detector's raw detections."""


@dataclass
class DetectionSet:
    """Per view (a COCO image): GT boxes (x1, y1, x2, y2 px), labels, ignored boxes, and per stage the boxes, scores
    and labels."""

    class_names: Sequence[str]
    gt: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)
    found: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = field(
        default_factory=lambda: {s: [] for s in STAGES}
    )

    def add_view(self, gt_boxes, gt_labels, ignored, ignored_labels, stages: dict[str, tuple[Any, Any, Any]]) -> None:
        """One view: GT boxes / labels, the boxes (and labels) to ignore, and for each of ``STAGES`` (boxes, scores,
        labels)."""
        self.gt.append(
            (
                _np(gt_boxes).reshape(-1, 4),
                _np(gt_labels).reshape(-1),
                _np(ignored).reshape(-1, 4),
                _np(ignored_labels).reshape(-1),
            )
        )
        for s in STAGES:
            boxes, scores, labels = stages[s]
            self.found[s].append((_np(boxes).reshape(-1, 4), _np(scores).reshape(-1), _np(labels).reshape(-1)))

    def evaluate(self) -> pd.DataFrame:
        """One row per (stage, classes = class-aware / class-agnostic, class, height): AP, AP50, recall50, gt."""
        rows = []
        for stage in STAGES:
            for agnostic in (False, True):
                rows += _coco_rows(self.gt, self.found[stage], self.class_names, agnostic, stage)
        return pd.DataFrame(rows)


def add_frame(found: DetectionSet, item: dict[str, Any], aux: dict[str, Any], detections2d) -> None:
    """One evaluated frame: the loader item's GT (and ignored) boxes per view, the proposals the 3D stage received
    (the model's ``aux``: boxes, views, scores2d, labels2d) and the detector's raw detections per view."""
    for v, (boxes, labels) in enumerate(zip(item["boxes2d"], item["labels2d"])):
        on_view = aux["views"] == v
        det = detections2d[v]
        found.add_view(
            boxes,
            labels,
            item["ignored2d"][v],
            item["ignored2d_labels"][v],
            {
                "proposals": (aux["boxes"][on_view], aux["scores2d"][on_view], aux["labels2d"][on_view]),
                "detections": (det["boxes"], det["scores"], det["labels"]),
            },
        )


def _np(x) -> np.ndarray:
    return x.detach().cpu().double().numpy() if torch.is_tensor(x) else np.asarray(x, dtype=np.float64)


def _annotation(i: int, image: int, box: np.ndarray, label: int, crowd: int = 0, score: float | None = None) -> dict:
    x1, y1, x2, y2 = (float(v) for v in box)
    ann = {"id": i, "image_id": image, "category_id": int(label) + 1, "bbox": [x1, y1, x2 - x1, y2 - y1]}
    ann.update(area=(y2 - y1) ** 2, iscrowd=crowd)  # the height squared: COCOeval's area ranges become heights
    if score is not None:
        ann["score"] = float(score)
    return ann


def _coco_rows(gt, found, class_names, agnostic: bool, stage: str) -> list[dict[str, Any]]:
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    anns, dets = [], []
    for image, ((boxes, labels, ignored, ignored_labels), (d_boxes, d_scores, d_labels)) in enumerate(zip(gt, found)):
        anns += [_annotation(0, image, b, lab) for b, lab in zip(boxes, labels)]
        # crowd regions: a detection on one (of its class, or any class when class-agnostic) is not counted
        anns += [_annotation(0, image, b, lab, crowd=1) for b, lab in zip(ignored, ignored_labels)]
        dets += [_annotation(0, image, b, lab, score=s) for b, s, lab in zip(d_boxes, d_scores, d_labels)]
    for i, a in enumerate(anns):  # COCO's annotation ids: unique, from 1 (loadRes numbers the detections)
        a["id"] = i + 1
    categories = [{"id": k + 1, "name": n} for k, n in enumerate(class_names)]
    coco = COCO()
    coco.dataset = {"images": [{"id": i} for i in range(len(gt))], "annotations": anns, "categories": categories}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        coco.createIndex()
        ranges = list(HEIGHTS.values())
        counts = [counts_of(anns, r) for r in ranges]
        if not dets:
            precision = recall = None
        else:
            results = coco.loadRes(dets)
            for a in results.dataset["annotations"]:  # loadRes recomputes areas from the boxes: heights again
                a["area"] = a["bbox"][3] ** 2
            ev = COCOeval(coco, results, "bbox")
            ev.params.areaRng = [[lo**2, hi**2 if math.isfinite(hi) else 1e10] for lo, hi in ranges]
            ev.params.areaRngLbl = list(HEIGHTS)
            ev.params.maxDets = [100]
            ev.params.useCats = 0 if agnostic else 1
            ev.evaluate()
            ev.accumulate()
            precision, recall = ev.eval["precision"], ev.eval["recall"]  # [T, R, K, A, M], [T, K, A, M]
    classes = ["all"] if agnostic else ["all", *class_names]
    rows = []
    for c, name in enumerate(classes):
        ks = slice(None) if name == "all" else slice(c - 1, c)
        for a, height in enumerate(HEIGHTS):
            n = counts[a] if name == "all" else counts_of(anns, ranges[a], c - 1)
            row = {"stage": stage, "classes": "class-agnostic" if agnostic else "class-aware", "class": name}
            row.update(height=height, gt=int(n))
            if precision is None:
                row.update(AP=0.0 if n else float("nan"), AP50=0.0 if n else float("nan"))
                row.update(recall50=0.0 if n else float("nan"))
            else:
                row.update(
                    AP=_mean(precision[:, :, ks, a, 0]),
                    AP50=_mean(precision[0, :, ks, a, 0]),
                    recall50=_mean(recall[0, ks, a, 0]),
                )
            rows.append(row)
    return rows


def counts_of(anns: list[dict], height_range, label: int | None = None) -> int:
    """GT boxes (not crowd) in a height range, of one class or all."""
    lo, hi = height_range
    return sum(
        1
        for a in anns
        if not a["iscrowd"] and lo**2 <= a["area"] < hi**2 and (label is None or int(a["category_id"]) - 1 == label)
    )


def _mean(x: np.ndarray) -> float:
    """COCOeval's mean over the defined entries (-1 = no GT in that class / range)."""
    x = x[x > -1]
    return float(np.mean(x)) if x.size else float("nan")


def summary(table: pd.DataFrame) -> dict[str, Any]:
    """The metrics_summary.json section: per stage and classes, the all-class row per height, and the class-aware
    per-class rows (all heights)."""
    out: dict[str, Any] = {}
    for (stage, classes), t in table.groupby(["stage", "classes"], sort=False):
        overall = t[t["class"] == "all"].set_index("height")
        entry = {h: _round_row(r) for h, r in overall[["AP", "AP50", "recall50", "gt"]].iterrows()}
        if classes == "class-aware":
            per = t[(t["class"] != "all") & (t["height"] == "all")].set_index("class")
            entry["per_class"] = {c: _round_row(r) for c, r in per[["AP", "AP50", "recall50", "gt"]].iterrows()}
        out.setdefault(stage, {})[classes] = entry
    return out


def _round_row(r) -> dict[str, Any]:
    return {k: (int(v) if k == "gt" else (None if not np.isfinite(v) else round(float(v), 4))) for k, v in r.items()}


def markdown(table: pd.DataFrame) -> str:
    """Two tables for metrics.md: AP / AP50 / recall by height (both stages, both class modes), and per class."""
    overall = table[table["class"] == "all"]
    wide = overall.pivot_table(index=["stage", "classes"], columns="height", values=["AP50", "recall50"], sort=False)
    wide = wide.reindex(columns=[(m, h) for m in ("AP50", "recall50") for h in HEIGHTS])
    wide.columns = [f"{m} {h}" for m, h in wide.columns]
    ap = overall[overall["height"] == "all"].set_index(["stage", "classes"])["AP"].rename("AP (all)")
    wide = pd.concat([ap, wide], axis=1).reset_index()
    per = table[(table["class"] != "all") & (table["height"] == "all") & (table["stage"] == "proposals")]
    per = per[["class", "gt", "AP", "AP50", "recall50"]]
    return (
        "## 2D detection (pycocotools; heights in px of the network input; non-evaluable objects ignored)\n\n"
        + wide.to_markdown(index=False, floatfmt=".3f")
        + "\n\nPer class, proposals (class-aware, all heights):\n\n"
        + per.to_markdown(index=False, floatfmt=".3f")
        + "\n"
    )


def headline(table: pd.DataFrame) -> dict[str, float]:
    """The 2D numbers of the metrics row: the proposals' class-aware AP50 and class-agnostic recall, all and >= 16 px."""

    def get(classes: str, height: str, metric: str) -> float:
        t = table[
            (table["stage"] == "proposals")
            & (table["classes"] == classes)
            & (table["class"] == "all")
            & (table["height"] == height)
        ]
        return float(t[metric].iloc[0]) if len(t) else float("nan")

    return {
        "AP50_2d": get("class-aware", "all", "AP50"),
        "AP50_2d_16px": get("class-aware", ">=16", "AP50"),
        "recall_2d_16px": get("class-agnostic", ">=16", "recall50"),
    }


def print_summary(summary2d: dict[str, Any], console=None) -> None:
    """The 2D metrics as a rich table (``smv2d eval``): per stage and class mode, AP / AP50 / recall by height."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    table = Table(title="2D detection (pycocotools; box heights in px of the network input)")
    for c in ("stage", "classes", "metric", *HEIGHTS):
        table.add_column(c, justify="left" if c in ("stage", "classes", "metric") else "right", no_wrap=True)
    for stage, modes in summary2d.items():
        for classes, entry in modes.items():
            for metric in ("AP", "AP50", "recall50"):
                values = [entry.get(h, {}).get(metric) for h in HEIGHTS]
                table.add_row(stage, classes, metric, *("-" if v is None else f"{v:.3f}" for v in values))
    width = console.width
    if not console.is_terminal:  # a log or a pipe gets rich's 80 columns: print the table at its full width
        console.width = max(width, 110)
    try:
        console.print(table)
    finally:
        console.width = width
