"""Is an object's heading in the pixels the network sees? A probe on raw image crops (ours: a measurement of the
world, not a model switch).

mAOE sits at the chance level on the synthetic world while the axis is learnt, and a linear probe on the trained
network's features finds no front / back in them (reports/orientation_probe.md). This asks the question one step
earlier: whether the network's input images carry the heading at all. Every GT box of a class with a heading (cones
and barriers left out) that projects into a camera with both sides at least `--min-px` pixels is cut out of the
network-input image (the preset's `data.image_size`, resized and cropped as training does; torchvision's
roi_align, a 10 % margin, `--crop` x `--crop` pixels). The target is the box's allocentric heading: the yaw
relative to the ray from the camera to the box centre in the ego's ground plane (0 = the object faces away from
the camera, its back in view; pi = it faces the camera), which the appearance determines alone. A small CNN
trained from scratch on the training split's crops regresses (sin, cos) of it (loss 1 - cos of the error); on the
validation split's crops it is scored by the median error modulo 2 pi and modulo pi (the axis alone), the
accuracy of the sign of cos (front or back in view, crops with |cos| > 0.5) and of the sign of sin (which way a
side view points, |sin| > 0.5). Accuracy near 0.5 = the pixels do not tell the direction at this size; near 1 =
they do, and a network that does not learn it fails to use them. With `--features CHECKPOINT` the same probe (two
conv blocks instead of three with pooling) reads that checkpoint's frozen image stage's RoI features (the level and
RoI size its 3D stage reads) instead of the pixels: whether the image stage keeps what the pixels show.

    python scripts/orientation_pixel_probe.py [--preset synth-cpu] [--set data.world_orientation_cues=two-tone] ...
    python scripts/orientation_pixel_probe.py --features work_dirs/synth-cpu/latest.pth   # the network's RoI features
"""

from __future__ import annotations

import argparse
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

from orientation_probe import SYMMETRIC, axis_error, heading_error  # the sibling script (scripts/ is on sys.path)


def crops(cfg, split: str, size: int, min_px: float, max_frames: int | None, model=None):
    """Per GT box view: the crop (3, size, size) in [0, 1] (with ``model``: its frozen image stage's RoI feature
    instead, (C, 7, 7) at the level the 3D stage reads), its allocentric heading and class."""
    import numpy as np
    import torch
    from torchvision.ops import roi_align

    from smv2d.data.classes import class_names
    from smv2d.data.factory import build_dataset
    from smv2d.data.loader import TorchDataset
    from smv2d.model.backbone import normalize_images

    source = build_dataset(cfg.data, split, progress=False)
    dataset = TorchDataset(source, cfg.data.image_size, cfg.data.crop_bottom)
    names = class_names("nuscenes")
    out = {"crop": [], "alpha": [], "label": []}
    for i in range(min(len(dataset), max_frames or len(dataset))):
        item = dataset[i]
        images = item["current"]["images"].float() / 255.0
        if model is not None:
            with torch.no_grad():
                level = model.backbone(normalize_images(item["current"]["images"]))[model.level]
        cam_xy = item["current"]["cam_to_ego"][:, :2, 3]
        gt = item["gt"]
        for cam, (boxes, index) in enumerate(zip(item["boxes2d"], item["boxes2d_index"])):
            if len(boxes) == 0:
                continue
            w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
            keep = (
                (w >= min_px)
                & (h >= min_px)
                & torch.tensor([names[int(c)] not in SYMMETRIC for c in gt["labels"][index]], dtype=torch.bool)
            )
            if not keep.any():
                continue
            b, g = boxes[keep], index[keep]
            margin = (
                0.1 * torch.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1).repeat(1, 2) * torch.tensor([-1, -1, 1, 1])
            )
            if model is None:
                out["crop"].append(roi_align(images[cam : cam + 1], [b + margin], size, aligned=True))
            else:  # the 3D stage's own RoI size and level (no margin: its RoIs are the boxes)
                out["crop"].append(
                    roi_align(
                        level[cam : cam + 1],
                        [b],
                        model.roi_features.roi_size,
                        spatial_scale=level.shape[-1] / images.shape[-1],
                        aligned=True,
                    )
                )
            ray = torch.atan2(gt["centers"][g, 1] - cam_xy[cam, 1], gt["centers"][g, 0] - cam_xy[cam, 0])
            out["alpha"].append(torch.remainder(gt["yaws"][g] - ray + math.pi, 2 * math.pi) - math.pi)
            out["label"].append(gt["labels"][g])
    result = {k: torch.cat(v) for k, v in out.items()}
    result["class"] = np.array([names[int(c)] for c in result["label"]])
    return result


def small_cnn(in_channels: int = 3, pixels: bool = True):
    """Pixels: three conv blocks with pooling; RoI features (7 x 7, already the image stage's output): two conv
    blocks; both keep the layout (which end is where) into the fully connected head."""
    from torch import nn

    def block(i, o):
        return [nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True)]

    trunk = (
        [*block(in_channels, 32), nn.MaxPool2d(2), *block(32, 64), nn.MaxPool2d(2), *block(64, 128)]
        if pixels
        else [*block(in_channels, 128), *block(128, 128)]
    )
    return nn.Sequential(
        *trunk,
        nn.AdaptiveAvgPool2d(4),
        nn.Flatten(),
        nn.Linear(128 * 16, 128),
        nn.ReLU(inplace=True),
        nn.Linear(128, 2),
    )


def train_probe(train: dict, epochs: int, seed: int):
    import torch

    torch.manual_seed(seed)
    model = small_cnn(train["crop"].shape[1], pixels=train["crop"].shape[1] == 3)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    n = len(train["alpha"])
    steps = epochs * math.ceil(n / 128)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    target = torch.stack([train["alpha"].sin(), train["alpha"].cos()], 1)
    model.train()
    for _ in range(epochs):
        for idx in torch.randperm(n).split(128):
            pred = torch.nn.functional.normalize(model(train["crop"][idx]), dim=1)
            loss = (1 - (pred * target[idx]).sum(1)).mean()  # 1 - cos(alpha_hat - alpha)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return model


def predict(model, data: dict):
    import torch

    model.eval()
    with torch.no_grad():
        out = torch.cat([model(c) for c in data["crop"].split(512)])
    return torch.atan2(out[:, 0], out[:, 1])


def scores(alpha_hat, alpha) -> dict:
    import torch

    err, axis = heading_error(alpha_hat, alpha), axis_error(alpha_hat, alpha)
    front_back = alpha.cos().abs() > 0.5
    side = alpha.sin().abs() > 0.5

    def accuracy(trig, mask):
        return (
            round(float((torch.sign(trig(alpha_hat[mask])) == torch.sign(trig(alpha[mask]))).float().mean()), 4)
            if mask.any()
            else float("nan")
        )

    def base_rate(trig, mask):  # the accuracy of always answering the more frequent sign
        positive = (trig(alpha[mask]) > 0).float().mean()
        return round(float(max(positive, 1 - positive)), 4) if mask.any() else float("nan")

    return {
        "crops": len(alpha),
        "median error (rad)": round(float(err.median()), 4),
        "median error modulo pi (rad)": round(float(axis.median()), 4),
        "front / back accuracy": accuracy(torch.cos, front_back),
        "front / back base rate": base_rate(torch.cos, front_back),
        "side direction accuracy": accuracy(torch.sin, side),
        "side direction base rate": base_rate(torch.sin, side),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="synth-cpu")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="config override (repeatable), e.g. data.image_size=704x256",
    )
    parser.add_argument("--crop", type=int, default=32, help="crop side in pixels")
    parser.add_argument("--min-px", type=float, default=6.0, help="smallest box side kept, network-input pixels")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-frames", type=int, default=None, help="frames per split (default: all)")
    parser.add_argument(
        "--features",
        type=Path,
        default=None,
        help="a checkpoint: probe its image stage's RoI features (the 3D stage's level and RoI size) "
        "instead of the pixels, on its own config's world and input size",
    )
    parser.add_argument("--report-dir", type=Path, default=Path("reports"))
    args = parser.parse_args(argv)
    import pandas as pd
    import torch

    from smv2d.config import apply_overrides, get_preset
    from smv2d.engine.checkpoint import git_commit
    from smv2d.report.metrics import _markdown
    from smv2d.utils.io import atomic_write_text

    network = None
    if args.features is not None:
        from smv2d.engine.evaluate import load_model

        network, cfg, ckpt = load_model(args.features, None, "cpu")
        network.eval()
        cfg = apply_overrides(cfg, args.overrides)
    else:
        cfg = apply_overrides(get_preset(args.preset), args.overrides)
    train = crops(cfg, cfg.data.train_split, args.crop, args.min_px, args.max_frames, network)
    val = crops(cfg, cfg.data.val_split, args.crop, args.min_px, args.max_frames, network)
    model = train_probe(train, args.epochs, args.seed)
    source = (
        "pixels"
        if network is None
        else f"RoI features of {args.features} ({network.level}, {network.roi_features.roi_size}x{network.roi_features.roi_size}; "
        f"{int(ckpt.get('iteration', 0))} iterations at {ckpt.get('commit', 'unknown')})"
    )
    setting = {
        "input": source,
        "image size": "x".join(map(str, cfg.data.image_size)),
        "cues": cfg.data.world_orientation_cues,
        "crop": args.crop if network is None else network.roi_features.roi_size,
        "min px": args.min_px,
        "train crops": len(train["alpha"]),
    }
    alpha_hat = predict(model, val)
    rows = [
        {**setting, "split": split, "class": "all", **scores(predicted, data["alpha"])}
        for split, data, predicted in (("train", train, predict(model, train)), ("val", val, alpha_hat))
    ]
    for name in sorted(set(val["class"])):
        mask = torch.from_numpy(val["class"] == name)
        rows.append({**setting, "split": "val", "class": name, **scores(alpha_hat[mask], val["alpha"][mask])})
    frame = pd.DataFrame(rows)
    tag = "_".join(
        f"{k.replace(' ', '')}{v}" for k, v in setting.items() if k in ("input", "crop", "image size", "cues")
    )
    out = args.report_dir / "orientation_pixels.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    csv = out.with_suffix(".csv")
    previous = pd.read_csv(csv) if csv.is_file() else pd.DataFrame()
    if len(previous):  # one report, a block per (input, crop, image size, cues): a rerun replaces its rows
        same = (
            (previous["input"] == setting["input"])
            & (previous["crop"] == setting["crop"])
            & (previous["image size"].astype(str) == setting["image size"])
            & (previous["cues"] == setting["cues"])
        )
        frame = pd.concat([previous[~same], frame], ignore_index=True)
    frame.to_csv(csv, index=False)
    command = "python scripts/orientation_pixel_probe.py " + " ".join(argv if argv is not None else sys.argv[1:])
    runs_log = out.with_name("orientation_pixels_runs.csv")
    runs = pd.read_csv(runs_log) if runs_log.is_file() else pd.DataFrame()
    runs = pd.concat(
        [
            runs[runs["setting"] != tag] if len(runs) else runs,
            pd.DataFrame(
                [
                    {
                        "setting": tag,
                        "dataset": f"{cfg.data.dataset} ({cfg.data.synth_world} world)",
                        "splits": f"fit on {cfg.data.train_split}, scored on {cfg.data.val_split}",
                        "commit": git_commit(),
                        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                        "command": command,
                    }
                ]
            ),
        ],
        ignore_index=True,
    )
    runs.to_csv(runs_log, index=False)
    lines = [
        "# Orientation: is the heading in the pixels? (ours, a probe on raw image crops)",
        "",
        __doc__.split("\n\n", 1)[1].split("\n\n    python")[0].replace("\n", " "),
        "",
        "## Provenance",
        "",
        _markdown(runs),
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
