"""Does the network see which way an object faces? A linear probe (ours, a measurement, not a model switch).

mAOE sits near chance on the synthetic world while the axis is learnt (mAOE modulo pi ~0.45): the predicted
heading is backwards for about half the objects. This asks where the front / back is lost. A checkpoint streams
a split as `smv2d eval` does; for every RoI that overlaps a GT box of a class with a heading (cones and barriers
left out) it records the final decoder query (what the head reads), the RoI feature averaged over its 7 x 7 cells
and the whole 7 x 7 grid (what the backbone gives; the grid keeps which end of the object is where), the
predicted heading (as decoded: with `model.heading_flip` after its classifier) and the GT one. The label is "the
predicted heading is backwards" (cos(GT yaw - predicted yaw) < 0); each probe on all RoIs and on those whose axis
is within pi/4 (where the label is well defined). A logistic regression fitted on the training split's RoIs and scored on the
validation split's says whether the features carry the answer a direction classifier would need: accuracy near
the base rate = they do not; well above = the head's sin / cos regression fails to use them. Also the median
heading error on validation RoIs as predicted and with the probe's flips applied (what such a classifier could
give on these features).

    python scripts/orientation_probe.py --checkpoint work_dirs/synth-cpu/latest.pth [--checkpoint ...]
"""

from __future__ import annotations

import argparse
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

SYMMETRIC = {"traffic_cone", "barrier"}
"""Classes without a heading to tell (the devkit scores no cone orientation and barriers modulo pi)."""


def collect(model, cfg, split: str, max_frames: int | None):
    """Per RoI on a GT box with a heading: query feature, pooled RoI feature and grid, predicted / GT yaw."""
    import torch

    from smv2d.data.classes import class_names
    from smv2d.data.factory import build_dataset
    from smv2d.data.loader import SceneOrderedSampler, TorchDataset
    from smv2d.engine.evaluate import stream
    from smv2d.model.head import BoxCoder, apply_heading_flip

    source = build_dataset(cfg.data, split, progress=False)
    dataset = TorchDataset(source, cfg.data.image_size, cfg.data.crop_bottom)
    order = list(SceneOrderedSampler(source.scene_indices(), shuffle=False))[: max_frames or None]
    names = class_names("nuscenes")
    captured = {}
    flip = (lambda out: None) if model.head.flip_branches is None else (lambda out: out.flip_logits[-1])
    hook = model.head.register_forward_hook(  # the heading as decoded (with model.heading_flip's classifier, flipped)
        lambda m, inputs, out: captured.update(query=inputs[0][-1], boxes=apply_heading_flip(out.boxes[-1], flip(out)))
    )
    rows = {"query": [], "roi": [], "roi_grid": [], "pred_yaw": [], "gt_yaw": []}
    torch.manual_seed(0)
    try:
        for _, item, out, _ in stream(model, dataset, order, "cpu", f"probe {split}"):
            aux = out["aux"][0]
            gt_index = aux["gt_index"]
            keep = (gt_index >= 0).nonzero(as_tuple=True)[0]
            keep = keep[
                torch.tensor(
                    [names[int(c)] not in SYMMETRIC for c in item["gt"]["labels"][gt_index[keep]]], dtype=torch.bool
                )
            ]
            if len(keep) == 0:
                continue
            g = gt_index[keep]
            rows["query"].append(captured["query"][keep])
            rows["roi"].append(out["memory"][0].features[keep].mean(dim=(2, 3)))
            rows["roi_grid"].append(out["memory"][0].features[keep].flatten(1))  # the layout kept (which end is where)
            rows["pred_yaw"].append(BoxCoder.to_boxes(captured["boxes"][keep])["yaws"])
            rows["gt_yaw"].append(item["gt"]["yaws"][g])
    finally:
        hook.remove()
    return {k: torch.cat(v) for k, v in rows.items()}


def fit_probe(x_train, y_train, x_val, weight_decay: float = 1e-3, steps: int = 200):
    """L2-regularised logistic regression (LBFGS on standardised features) -> probabilities on train and val."""
    import torch

    mean, std = x_train.mean(0), x_train.std(0).clamp(min=1e-6)
    a, b = (x_train - mean) / std, (x_val - mean) / std
    w = torch.zeros(a.shape[1], requires_grad=True)
    bias = torch.zeros(1, requires_grad=True)
    opt = torch.optim.LBFGS([w, bias], max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = (
            torch.nn.functional.binary_cross_entropy_with_logits(a @ w + bias, y_train.float())
            + weight_decay * w.square().sum()
        )
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return torch.sigmoid(a @ w + bias), torch.sigmoid(b @ w + bias)


def heading_error(pred, gt):
    import torch

    d = torch.remainder(pred - gt + math.pi, 2 * math.pi) - math.pi
    return d.abs()


def axis_error(pred, gt):
    """Heading error modulo pi (the axis alone)."""
    import torch

    e = heading_error(pred, gt)
    return torch.minimum(e, math.pi - e)


def probe_row(feature: str, subset: str, train: dict, val: dict) -> dict:
    """Fit the probe on the training RoIs' ``feature``, score it on the validation RoIs."""
    import torch

    y_tr = heading_error(train["pred_yaw"], train["gt_yaw"]) > math.pi / 2
    error_va = heading_error(val["pred_yaw"], val["gt_yaw"])
    y_va = error_va > math.pi / 2
    p_tr, p_va = fit_probe(train[feature].float(), y_tr, val[feature].float())
    flipped = torch.where(p_va > 0.5, val["pred_yaw"] + math.pi, val["pred_yaw"])
    return {
        "RoIs": subset,
        "feature": feature,
        "dims": int(train[feature].shape[1]),
        "train RoIs": len(y_tr),
        "val RoIs": len(y_va),
        "backwards (val, base rate)": round(float(y_va.float().mean()), 4),
        "majority accuracy (val)": round(float(max(y_va.float().mean(), 1 - y_va.float().mean())), 4),
        "probe accuracy (train)": round(float(((p_tr > 0.5) == y_tr).float().mean()), 4),
        "probe accuracy (val)": round(float(((p_va > 0.5) == y_va).float().mean()), 4),
        "median heading error as predicted (val, rad)": round(float(error_va.median()), 4),
        "mean heading error as predicted (val, rad)": round(float(error_va.mean()), 4),
        "mean heading error with the probe's flips (val, rad)": round(
            float(heading_error(flipped, val["gt_yaw"]).mean()), 4
        ),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, action="append", required=True, help="repeatable: one probe each")
    parser.add_argument("--max-frames", type=int, default=None, help="frames per split (default: all)")
    parser.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = parser.parse_args(argv)
    import pandas as pd
    import torch

    from smv2d.engine.checkpoint import git_commit
    from smv2d.engine.evaluate import load_model
    from smv2d.report.metrics import _markdown
    from smv2d.utils.io import atomic_write_text

    results, runs = [], []
    for checkpoint in args.checkpoint:
        model, cfg, ckpt = load_model(checkpoint, None, "cpu")
        model.eval()
        train = collect(model, cfg, cfg.data.train_split, args.max_frames)
        val = collect(model, cfg, cfg.data.val_split, args.max_frames)
        runs.append(
            {
                "checkpoint": str(checkpoint),
                "trained at commit": ckpt.get("commit", "unknown"),
                "iterations": int(ckpt.get("iteration", 0)),
                "model.heading_flip": cfg.model.heading_flip,
                "seed": cfg.train.seed,
            }
        )
        for subset in ("all", "axis within pi/4"):
            tr, va = (
                torch.ones(len(d["gt_yaw"]), dtype=torch.bool)
                if subset == "all"
                else axis_error(d["pred_yaw"], d["gt_yaw"]) < math.pi / 4
                for d in (train, val)
            )
            for feature in ("query", "roi", "roi_grid"):
                results.append(
                    {
                        "checkpoint": checkpoint.parent.name,
                        **probe_row(
                            feature, subset, {k: v[tr] for k, v in train.items()}, {k: v[va] for k, v in val.items()}
                        ),
                    }
                )
    frame = pd.DataFrame(results)
    out = args.report_dir / "orientation_probe.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(out.with_suffix(".csv"), index=False)
    lines = [
        "# Orientation: does the network see which way an object faces? (ours, a linear probe)",
        "",
        __doc__.split("\n\n", 1)[1].split("\n\n    python")[0].replace("\n", " "),
        "",
        "## Provenance",
        "",
        _markdown(
            pd.DataFrame(
                {
                    "field": ["dataset", "splits", "commit", "date", "command"],
                    "value": [
                        f"{cfg.data.dataset} ({cfg.data.synth_world} world)",
                        f"fit on {cfg.data.train_split}, scored on {cfg.data.val_split}",
                        git_commit(),
                        datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                        "python scripts/orientation_probe.py " + " ".join(argv or sys.argv[1:]),
                    ],
                }
            )
        ),
        "",
        _markdown(pd.DataFrame(runs)),
        "",
        "## Probe",
        "",
        _markdown(frame),
        "",
    ]
    atomic_write_text(out, "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
