"""What the 3D stage trains on while the 2D detector learns beside it (ours; issue 41's links): every ``--every``
iterations of a preset's training, the gradient norm of the 2D losses and of the 3D loss on the shared backbone + FPN,
on the 2D detector and on the 3D stage (separately, before the step), and the proposals the 3D stage receives: per
view, how many are GT boxes the detector missed (added in training), and the share of the detector's own that lie on
a GT box (IoU >= 0.5).

    python scripts/joint_training_links.py synth-cpu-image --iters 60 --every 10 --set train.detector_pretrain_iters=0
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import pandas as pd
import torch
from torchvision.ops import box_iou

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smv2d.config import apply_overrides, resolve  # noqa: E402
from smv2d.engine.checkpoint import git_commit  # noqa: E402
from smv2d.engine.train import Trainer  # noqa: E402
from smv2d.report.script_report import write_script_report  # noqa: E402
from smv2d.utils.tensors import to_device  # noqa: E402


def grad_norm(loss: torch.Tensor, params: list[torch.Tensor]) -> float:
    params = [p for p in params if p.requires_grad]
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    found = [g for g in grads if g is not None]
    return float(torch.sqrt(sum((g.double() ** 2).sum() for g in found))) if found else 0.0


def proposal_stats(proposals, batch) -> dict[str, float]:
    views = len(proposals)
    own = [p["boxes"][~p["is_gt"]] for p in proposals]
    on_gt = [
        float((box_iou(o, batch["boxes2d"][0][v].to(o)).max(1).values >= 0.5).sum())
        if len(o) and len(batch["boxes2d"][0][v])
        else 0.0
        for v, o in enumerate(own)
    ]
    n_own = sum(len(o) for o in own)
    return {
        "proposals_per_view": sum(len(p["boxes"]) for p in proposals) / views,
        "gt_added_per_view": sum(int(p["is_gt"].sum()) for p in proposals) / views,
        "detections_on_gt": sum(on_gt) / n_own if n_own else float("nan"),
        "gt_per_view": sum(len(b) for b in batch["boxes2d"][0]) / views,
    }


def measure(trainer: Trainer, batch) -> dict[str, float]:
    model = trainer.model
    groups = {"backbone": list(model.backbone.parameters()), "detector2d": list(model.detector2d.parameters())}
    taken = {id(p) for g in groups.values() for p in g}
    groups["3d"] = [p for p in model.parameters() if id(p) not in taken]
    seen: dict = {}
    select = model._detect

    def spy(*args, **kwargs):
        detections, losses = select(*args, **kwargs)
        seen["detections"] = detections
        return detections, losses

    model._detect = spy
    try:
        b = to_device(batch, trainer.info.device)
        out = trainer.net(b, trainer._memory_for(b))
    finally:
        del model._detect
    from smv2d.model.detector2d import select_proposals

    proposals = select_proposals(seen["detections"], model._targets(b), model.options.proposal_cfg)
    losses = out["losses"]
    loss_2d = sum(v for k, v in losses.items() if k.endswith("2d"))
    row = {"loss_2d": float(loss_2d), "loss_3d": float(losses["loss_3d"])}
    for name, params in groups.items():
        row[f"grad_2d_{name}"] = grad_norm(loss_2d, params) if torch.is_tensor(loss_2d) else 0.0
        row[f"grad_3d_{name}"] = grad_norm(losses["loss_3d"], params)
    return {**row, **proposal_stats(proposals, b)}


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("preset")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--resume", type=Path, help="start from this checkpoint of the same preset (its iteration)")
    ap.add_argument("--out", default="joint_training_links")
    ap.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = ap.parse_args(argv)
    cfg = apply_overrides(resolve(args.preset), args.overrides)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, work_dir=tmp, progress=False, device="cpu")
        if args.resume:
            trainer.load(args.resume)
        batches = trainer.batches()
        for it in range(trainer.iteration, trainer.iteration + args.iters):
            batch = next(batches)
            if it >= cfg.train.detector_pretrain_iters and it % args.every == 0:
                rows.append({"iteration": it, **measure(trainer, batch)})
                print(rows[-1], flush=True)
            trainer.step(batch)
    table = pd.DataFrame(rows).round(3)
    about = (
        "Per measured iteration: the gradient norms of the 2D losses and of the 3D loss (eq. 21's two parts, each "
        "alone, before the step) on the backbone + FPN, the 2D detector and the 3D stage; the proposals the 3D stage "
        "trains on (per view; GT boxes the detector missed are added, select_proposals); the share of the "
        "detector's own proposals on a GT box (IoU >= 0.5); the GT boxes per view."
    )
    provenance = f"Preset {cfg.name}, detector {cfg.model.detector}, overrides {args.overrides or 'none'}; the default synthetic world's training split"
    write_script_report(
        args.out,
        "What the 3D stage trains on while the detector learns",
        about,
        provenance,
        table,
        "joint_training_links.py",
        argv,
        commit=git_commit(),
        report_dir=args.report_dir,
    )


if __name__ == "__main__":
    main(sys.argv[1:])
