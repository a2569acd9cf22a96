"""`smv2d eval`: stream each scene of a split in order (the previous-frame memory reset at every scene
start), write the official results (nuScenes results JSON / AV2 detections feather), run the official
evaluator and write metrics_summary.json, metrics.md and metrics.csv (plus FPS and the temporal-stereo
diagnostics of ``smv2d.engine.diagnostics``: a ``diagnostics`` section in metrics_summary.json and
metrics.md, the per-RoI table in diagnostics.csv)."""

from __future__ import annotations

import dataclasses
import json
import platform
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pandas as pd
import torch
from rich.progress import track

from smv2d.config import ExperimentConfig, apply_overrides, from_dict, to_dict
from smv2d.config.schema import DataConfig
from smv2d.data.classes import CLASS_NAMES
from smv2d.data.factory import build_dataset, check_same_classes, resolve_dataroot
from smv2d.data.loader import SceneOrderedSampler, TorchDataset, collate
from smv2d.data.nuscenes_dataset import MAX_BOXES_PER_SAMPLE
from smv2d.engine import diagnostics, eval2d
from smv2d.engine.box_tracker import TrackerSettings, track_box_velocities
from smv2d.engine.checkpoint import git_commit, load_checkpoint
from smv2d.errors import CheckpointError, ConfigError, DataError
from smv2d.model.build import build_model
from smv2d.model.queries import query_strategy
from smv2d.utils.io import atomic_write_text, check_writable, output_folder
from smv2d.utils.tensors import to_device


def run_provenance(data, root, split: str, cfg, checkpoint, ckpt: dict, overrides) -> dict[str, Any]:
    """What an evaluation of a checkpoint names in its files: dataset, split, preset, detector, checkpoint and
    iteration, the overrides, this commit and the one the checkpoint was trained at."""
    return {
        "dataset": f"{data.dataset} ({root})",
        "split": split,
        "preset": cfg.name,
        "detector": cfg.model.detector,
        "checkpoint": str(checkpoint),
        "iteration": int(ckpt.get("iteration", 0)),
        **({"overrides": ", ".join(overrides)} if overrides else {}),
        "commit": git_commit(),
        "trained_at_commit": ckpt.get("commit", "unknown"),
    }


def evaluation_overrides(cfg: ExperimentConfig, overrides: Sequence[str]) -> list[str]:
    """``--set`` overrides on a checkpoint's config: swapping a frozen learned detector (``model.freeze_detector2d``)
    for another (the oracle) also unfreezes it, as the frozen one is replaced, not kept."""
    swapped = any(o.partition("=")[0].strip() == "model.detector" for o in overrides)
    if swapped and cfg.model.freeze_detector2d:
        return ["model.freeze_detector2d=false", *overrides]
    return list(overrides)


def load_model(
    checkpoint: str | Path,
    requested: ExperimentConfig | None = None,
    device: str = "cpu",
    overrides: Sequence[str] = (),
):
    """The model of a checkpoint (its own config); ``requested`` must describe the same model. ``overrides``
    (``section.field=value``) change the checkpoint's config before the model is built, e.g. an inference-time
    switch such as ``model.motion_velocity=oracle``; the weights must still fit the changed model."""
    ckpt = load_checkpoint(checkpoint)
    try:
        cfg = from_dict(ckpt["config"])
    except Exception as e:
        raise CheckpointError(f"{checkpoint}: its config does not load with this version of smv2d: {e}") from None
    trained_with = cfg.model.detector
    if overrides:
        overrides = evaluation_overrides(cfg, overrides)
        cfg = apply_overrides(cfg, overrides)
    if requested is not None:
        a, b = to_dict(cfg)["model"], to_dict(requested)["model"]
        diff = [f"model.{k} (checkpoint {a[k]!r}, requested {b[k]!r})" for k in a if k != "pretrained" and a[k] != b[k]]
        if diff:
            raise CheckpointError(
                f"{checkpoint}: the checkpoint's model differs from the requested one in " + "; ".join(diff[:5])
            )
    state = ckpt["model"]
    if cfg.model.detector != trained_with:  # e.g. the oracle's proposals on a learned detector's checkpoint
        if cfg.model.detector != "oracle":
            raise CheckpointError(
                f"{checkpoint}: trained with model.detector = {trained_with}; at evaluation it can only be swapped "
                f"for the oracle (model.detector=oracle, the diagnostic upper bound), not for {cfg.model.detector}"
            )
        model = build_model(cfg, levels_of=trained_with)  # the same image stage, the oracle's proposals
        state = {k: v for k, v in state.items() if not k.startswith("detector2d.")}
        state.update({f"detector2d.{k}": v for k, v in model.detector2d.state_dict().items()})
    else:
        model = build_model(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        changed = (
            f" with the overrides {list(overrides)} (they change the model's parameters; only settings that "
            "keep the weights can be changed at evaluation)"
            if overrides
            else ""
        )
        raise CheckpointError(
            f"{checkpoint}: weights do not match the model of its config{changed} "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return model.to(device).eval(), cfg, ckpt


def check_recorded_dataroot(checkpoint: str | Path, trained: DataConfig, data: DataConfig) -> None:
    """Where the evaluation reads the dataset the checkpoint recorded (no --dataroot given), that folder must still
    exist: one line naming it and the way to point elsewhere, rather than a dataroot error about a path the user
    never typed."""
    root = data.dataroot
    if (
        not root
        or root != trained.dataroot
        or data.dataset in ("synth", "synth-av2")
        or Path(root).expanduser().exists()
    ):
        return
    relative = (
        "" if Path(root).is_absolute() else f" (recorded relative to the folder training ran in; here: {Path.cwd()})"
    )
    raise DataError(
        f"{checkpoint}: the dataset it was trained on, data.dataroot = {root} (recorded in the checkpoint), no "
        f"longer exists{relative}; give --dataroot DIR where the copy is now (or --set data.dataroot=DIR)"
    )


def write_official_results(fmt: str, items, out_dir: Path) -> Path:
    """The official results file of ``items`` [(Frame, Detections)]: results_nusc.json or detections.feather."""
    if fmt == "nuscenes":
        from smv2d.data.nuscenes_dataset import detections_to_nuscenes, write_nuscenes_results

        return write_nuscenes_results(out_dir / "results_nusc.json", detections_to_nuscenes(items))
    from smv2d.data.av2 import detections_to_av2_dataframe, write_av2_detections

    return write_av2_detections(out_dir / "detections.feather", detections_to_av2_dataframe(items))


def score_results(fmt: str, source, path: Path, out_dir: Path, eval_cfg=None) -> tuple[dict, dict]:
    """Score an official results file with the official evaluator of the format against ``source`` (the
    split's dataset); returns (the evaluator's summary, a flat metrics row). Both formats leave a
    metrics_summary.json in ``out_dir``."""
    from smv2d.config.schema import EvalConfig

    eval_cfg = eval_cfg or EvalConfig()
    if fmt == "nuscenes":
        from smv2d.data.nuscenes_dataset import evaluate_nuscenes
        from smv2d.report.metrics import nuscenes_summary_row

        summary = evaluate_nuscenes(path, source.nusc, source.split, out_dir, eval_cfg.nuscenes_eval_config)
        return summary, nuscenes_summary_row(summary)
    from smv2d.data.av2 import evaluate_av2
    from smv2d.report.metrics import av2_summary_row

    _, summary = evaluate_av2(
        path,
        source.dataroot,
        source.split,
        max_range=eval_cfg.av2_max_range,
        n_jobs=eval_cfg.av2_n_jobs,
        sweeps=[key for _, key in source.entries],
    )
    atomic_write_text(out_dir / "metrics_summary.json", json.dumps(summary, indent=2))
    return summary, av2_summary_row(summary)


def evaluated_classes(fmt: str, summary: dict, source=None) -> dict[str, str]:
    """The provenance lines of the classes the mAP averages (AV2: those with a scorable GT box, of its 26) and, for
    AV2, the annotated boxes of categories outside the 26 (e.g. OFFICIAL_SIGNALER), which are not scored."""
    if fmt != "av2":
        return {}
    from smv2d.data.av2 import NOT_EVALUATED
    from smv2d.data.classes import AV2_CLASS_NAMES

    skipped = getattr(source, "not_evaluated", None) or {}
    return {
        "categories": f"{len(summary['categories'])} of the {len(AV2_CLASS_NAMES)} AV2 evaluation categories "
        f"({summary['categories_source']})",
        "not_scored": (", ".join(f"{n} {c}" for c, n in skipped.items()) if skipped else "none")
        + f" (annotation categories outside the {len(AV2_CLASS_NAMES)}: {', '.join(NOT_EVALUATED)}; av2 does not "
        "score them)",
    }


def check_evaluable(fmt: str, source) -> None:
    """Before any inference: what the official evaluator of the format needs from the split beyond what
    training reads (nuScenes: a LIDAR_TOP record per sample, for DetectionEval's ego distances; AV2: each
    log's vector map, for the ROI filter); one line naming what is missing."""
    if fmt == "nuscenes":
        lacking = [key for _, key in source.entries if "LIDAR_TOP" not in source.nusc.get("sample", key)["data"]]
        if lacking:
            raise DataError(
                f"{source.dataroot / source.version}: {len(lacking)} of the {len(source)} samples of split "
                f"{source.split!r} have no LIDAR_TOP sample_data record (e.g. sample {lacking[0]!r}); the "
                "devkit's DetectionEval takes each sample's ego pose from it (lidar files are not read); "
                "training works without it"
            )
        return
    from smv2d.data.av2 import check_maps

    check_maps(source.split_dir, source.scenes)  # an AV2 scene is a log


def write_reports(
    out_dir: Path, fmt: str, row: dict, provenance: dict, report: bool, extra: list[str] | None = None
) -> dict[str, float]:
    """metrics.md / metrics.csv (and, with ``report``, the Table I / III layout); returns the per-class AP."""
    from smv2d.report.metrics import write_main_table_report, write_metrics

    per_class = {k[3:]: v for k, v in row.items() if k.startswith("AP/")}
    write_metrics(out_dir, row, provenance, per_class, extra=extra)
    if report:
        write_main_table_report(out_dir, fmt, row, provenance)
    return per_class


def official_scores(fmt: str, source, items, out_dir: Path, eval_cfg=None) -> tuple[dict, dict]:
    """Write the official results of ``items`` and score them (``write_official_results`` + ``score_results``)."""
    return score_results(fmt, source, write_official_results(fmt, items, out_dir), out_dir, eval_cfg)


def velocity_reference(source, items, summary: dict, eval_cfg) -> dict[str, float]:
    """The model's mAVE / mAAE beside those of the same boxes with zero velocity (the devkit's TP matching does not
    read the velocity, so the matched boxes are the same; the attribute follows the speed, so mAAE changes too):
    mAVE at about the zero-velocity level means the velocities carry no motion."""
    zero = [(f, dataclasses.replace(d, velocities=np.zeros_like(d.velocities))) for f, d in items]
    with tempfile.TemporaryDirectory() as tmp:
        reference, _ = official_scores("nuscenes", source, zero, Path(tmp), eval_cfg)
    ours, still = summary["tp_errors"], reference["tp_errors"]
    return {
        "mAVE": ours["vel_err"],
        "mAVE_zero_velocity": still["vel_err"],
        "mAVE / zero velocity": ours["vel_err"] / still["vel_err"] if still["vel_err"] else float("nan"),
        "mAAE": ours["attr_err"],
        "mAAE_zero_velocity": still["attr_err"],
    }


def stream(
    model,
    dataset: TorchDataset,
    order: Sequence[int],
    device: str = "cpu",
    description: str = "eval",
    progress: bool = True,
) -> Iterator[tuple[int, dict[str, Any], dict[str, Any], float]]:
    """The frames ``order`` (scene by scene, in time order) through the model as at evaluation: each frame reads
    the previous frame's memory, reset at every scene start. Yields (index, loader item, model output, seconds
    of the forward pass)."""
    memory: list = [None]
    for i in track(order, description=description, disable=not progress, transient=True):
        item = dataset[i]
        if item["scene_start"]:
            memory = [None]
        start = time.perf_counter()
        with torch.no_grad():
            out = model(to_device(collate([item]), torch.device(device)), memory, compute_loss=False)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        seconds = time.perf_counter() - start
        memory = out["memory"]
        yield i, item, out, seconds


def evaluate(
    checkpoint: str | Path,
    data: DataConfig | None = None,
    split: str | None = None,
    out_dir: str | Path | None = None,
    requested: ExperimentConfig | None = None,
    device: str = "cpu",
    progress: bool = True,
    report: bool = False,
    overrides: Sequence[str] = (),
    stored_features: bool = False,
) -> dict[str, Any]:
    """``stored_features`` (ours, speed): a frozen image stage's features are read from (and written to) its
    ``model.feature_cache_dir`` store, as in training: the same detections, several times faster where many runs
    evaluate one frozen image stage (the ablations' warm start); FPS is then not measured (nan)."""
    model, cfg, ckpt = load_model(checkpoint, requested, device, overrides)
    if stored_features:
        if not (cfg.model.freeze_image_stage and cfg.model.feature_cache_dir):
            raise ConfigError(
                f"{checkpoint}: --stored-features reads a frozen image stage's features from its store, "
                f"but this checkpoint has model.freeze_image_stage={cfg.model.freeze_image_stage}, "
                f"model.feature_cache_dir={cfg.model.feature_cache_dir!r} (both needed: true and a folder)"
            )
        model.stored_features_at_eval = True
    data = data or cfg.data
    check_same_classes(cfg.data.dataset, data.dataset, checkpoint)
    check_recorded_dataroot(checkpoint, cfg.data, data)
    if data.image_size != cfg.data.image_size:
        data = dataclasses.replace(data, image_size=cfg.data.image_size)
    split = split or data.val_split
    fmt, root, version = resolve_dataroot(data, progress)
    source = build_dataset(data, split, progress)
    check_evaluable(fmt, source)
    out_dir = Path(out_dir or Path(checkpoint).parent / f"eval_{split}")
    check_writable(out_dir, "the output folder")
    with output_folder(out_dir):  # a failure leaves no empty or partial folder behind
        dataset = TorchDataset(source, cfg.data.image_size, data.crop_bottom, ignored_boxes=True)
        order = list(SceneOrderedSampler(source.scene_indices(), shuffle=False))
        items, seconds = [], 0.0
        found2d = eval2d.DetectionSet(source.classes)
        # the oracles' noise (model.oracle_prior_noise, oracle_velocity_noise) is the same every run
        torch.manual_seed(0)
        records, proposals = [], []
        for i, item, out, dt in stream(model, dataset, order, device, f"eval {split}", progress):
            seconds += dt
            det = out["detections"][0]
            keep = det.scores >= cfg.eval.score_threshold
            det = dataclasses.replace(det, **{f.name: getattr(det, f.name)[keep] for f in dataclasses.fields(det)})
            items.append((source.frame(source.entries[i][1]), det))
            aux = {k: (v.cpu() if torch.is_tensor(v) else v) for k, v in out["aux"][0].items()}
            records.append(diagnostics.roi_records(aux, item, i))
            proposals.append(diagnostics.proposal_counts(aux, item, cfg.model.min_proposal_size))
            eval2d.add_frame(found2d, item, aux, out["detections2d"])
        fps = len(order) / seconds if seconds > 0 and not stored_features else float("nan")
        if cfg.eval.box_velocity == "tracker":  # ours: the velocity of a tracker over the boxes
            items = track_box_velocities(items, TrackerSettings())

        summary, row = official_scores(fmt, source, items, out_dir, cfg.eval)
        row["FPS"] = fps
        table = (
            pd.concat([r for r in records if not r.empty], ignore_index=True)
            if any(not r.empty for r in records)
            else pd.DataFrame()
        )
        table2d = found2d.evaluate()
        table2d.to_csv(out_dir / "metrics_2d.csv", index=False)
        diag = {**diagnostics.summarise(table), "proposals": diagnostics.proposal_summary(proposals)}
        if fmt == "nuscenes":  # the velocity against no motion at all, on the same matched boxes
            diag["velocity"] = {**velocity_reference(source, items, summary, cfg.eval), **(diag.get("velocity") or {})}
        if summary.get("mAOE_mod_pi") is not None:  # ours, nuScenes: beside the devkit's mAOE
            diag["mAOE_mod_pi"] = round(float(summary["mAOE_mod_pi"]), 4)
        row.update(diagnostics.headline(diag))
        table.to_csv(out_dir / "diagnostics.csv", index=False)
        summary_path = out_dir / "metrics_summary.json"
        written = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        summary2d = eval2d.summary(table2d)
        row.update(eval2d.headline(table2d))
        atomic_write_text(
            summary_path, json.dumps({**written, "detection_2d": summary2d, "diagnostics": diag}, indent=2)
        )
        provenance = {
            **run_provenance(data, root, split, cfg, checkpoint, ckpt, overrides),
            "device": device
            if device != "cpu"
            else f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)",
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "samples": len(order),
            "fps": round(fps, 2),
            **(
                {"image_stage": "features read from model.feature_cache_dir (--stored-features): FPS not measured"}
                if stored_features
                else {}
            ),
            "method": f"StereoMV2D-{cfg.model.decoder_frames} ({cfg.model.query} queries)",
            "img_size": "x".join(map(str, cfg.data.image_size)),
            "backbone": cfg.model.backbone,
            "frames": "2" if query_strategy(cfg.model.query).reads_history or cfg.model.decoder_frames == "T" else "1",
            **evaluated_classes(fmt, summary, source),
        }
        extra = [eval2d.markdown(table2d), *diagnostics.markdown(diag)]
        per_class = write_reports(out_dir, fmt, row, provenance, report, extra=extra)
        return {
            "detection_2d": summary2d,
            "row": row,
            "per_class": per_class,
            "provenance": provenance,
            "out_dir": out_dir,
            "summary": summary,
            "diagnostics": diag,
        }


def evaluate_2d(
    checkpoint: str | Path,
    data: DataConfig | None = None,
    split: str | None = None,
    out_dir: str | Path | None = None,
    device: str = "cpu",
    progress: bool = True,
    overrides: Sequence[str] = (),
) -> dict[str, Any]:
    """``smv2d eval --2d``: the image stage and the 2D detector alone on a split (no 3D stage), scored by
    ``smv2d.engine.eval2d``; writes metrics_2d.csv / .md / .json to ``out_dir``."""
    model, cfg, ckpt = load_model(checkpoint, None, device, overrides)
    data = data or cfg.data
    check_recorded_dataroot(checkpoint, cfg.data, data)
    if data.image_size != cfg.data.image_size:
        data = dataclasses.replace(data, image_size=cfg.data.image_size)
    split = split or data.val_split
    _, root, _ = resolve_dataroot(data, progress)
    source = build_dataset(data, split, progress)
    out_dir = Path(out_dir or Path(checkpoint).parent / f"eval_{split}")
    check_writable(out_dir, "the output folder")
    with output_folder(out_dir):  # a failure leaves no empty or partial folder behind
        dataset = TorchDataset(source, cfg.data.image_size, data.crop_bottom, ignored_boxes=True)
        found = eval2d.DetectionSet(source.classes)
        for i in track(range(len(dataset)), description=f"eval 2D {split}", disable=not progress, transient=True):
            item = dataset[i]
            with torch.no_grad():
                out = model(
                    to_device(collate([item]), torch.device(device)), None, compute_loss=False, detector_only=True
                )
            props = out["proposals"]
            aux = {
                "boxes": torch.cat([p["boxes"] for p in props]).cpu(),
                "views": torch.cat([torch.full((len(p["boxes"]),), v) for v, p in enumerate(props)]),
                "scores2d": torch.cat([p["scores"] for p in props]).cpu(),
                "labels2d": torch.cat([p["labels"] for p in props]).cpu(),
            }
            eval2d.add_frame(found, item, aux, [{k: v.cpu() for k, v in d.items()} for d in out["detections2d"]])
        table = found.evaluate()
        provenance = {
            **run_provenance(data, root, split, cfg, checkpoint, ckpt, overrides),
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "samples": len(dataset),
        }
        summary = eval2d.summary(table)
        table.to_csv(out_dir / "metrics_2d.csv", index=False)
        atomic_write_text(out_dir / "metrics_2d.json", json.dumps({"provenance": provenance, **summary}, indent=2))
        head = "\n".join(f"- {k}: {v}" for k, v in provenance.items())
        atomic_write_text(out_dir / "metrics_2d.md", f"# 2D metrics\n\n{head}\n\n" + eval2d.markdown(table))
        return {"summary": summary, "table": table, "provenance": provenance, "out_dir": out_dir}


def time_frames(checkpoint: str | Path, frames: int = 30, warmup: int = 3, device: str = "cpu") -> dict[str, Any]:
    """Frames per second of the full pipeline as ``evaluate`` measures it (forward passes only, batch 1, memory
    streamed), over the validation split's first ``warmup + frames`` frames in scene order, the first ``warmup``
    not timed: meant to run with nothing else on the machine (ours: the ablations' FPS pass)."""
    model, cfg, _ = load_model(checkpoint, None, device, ())
    check_recorded_dataroot(checkpoint, cfg.data, cfg.data)
    source = build_dataset(cfg.data, cfg.data.val_split, False)
    order = list(SceneOrderedSampler(source.scene_indices(), shuffle=False))[: warmup + frames]
    if len(order) <= warmup:
        raise ConfigError(
            f"{checkpoint}: split {cfg.data.val_split!r} has {len(order)} samples, fewer than "
            f"warmup + 1 = {warmup + 1}; lower the warm-up"
        )
    seconds = [
        dt
        for _, _, _, dt in stream(
            model, TorchDataset(source, cfg.data.image_size, cfg.data.crop_bottom), order, device, "time frames", False
        )
    ][warmup:]
    return {
        "fps": len(seconds) / sum(seconds),
        "frames": len(seconds),
        "warmup": warmup,
        "device": device,
        "threads": torch.get_num_threads(),
    }


def evaluate_results(
    results: str | Path,
    cfg: ExperimentConfig,
    split: str | None = None,
    out_dir: str | Path | None = None,
    progress: bool = True,
    report: bool = False,
) -> dict[str, Any]:
    """Score an external results file (a nuScenes results JSON or an AV2 detections feather, e.g. another
    model's) on ``cfg.data``'s split with the official evaluator, into the same files as ``evaluate``:
    metrics_summary.json, metrics.md, metrics.csv and, with ``report``, the Table I / III layout."""
    results = Path(results)
    data = cfg.data
    split = split or data.val_split
    fmt, root, _ = resolve_dataroot(data, progress)
    expected = ".json" if fmt == "nuscenes" else ".feather"
    if not results.is_file():
        raise DataError(f"{results}: results file not found")
    if results.suffix != expected:
        raise DataError(
            f"{results}: {'a nuScenes' if fmt == 'nuscenes' else 'an AV2'} dataset's results file is "
            f"{'a results JSON' if fmt == 'nuscenes' else 'a detections feather'} (*{expected}); "
            f"data.dataset = {data.dataset}"
        )
    source = build_dataset(data, split, progress)
    check_evaluable(fmt, source)
    out_dir = Path(out_dir or results.parent / f"eval_{split}")
    if fmt == "nuscenes":
        check_nuscenes_results(results, source)
    else:
        from smv2d.data.av2 import check_av2_detections

        check_av2_detections(results, source)
    check_writable(out_dir, "the output folder")
    with output_folder(out_dir):  # a failure leaves no empty or partial folder behind
        summary, row = score_results(fmt, source, results, out_dir, cfg.eval)
        provenance = {
            "dataset": f"{data.dataset} ({root})",
            "split": split,
            "results": str(results),
            "commit": git_commit(),
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "samples": len(source),
            "method": "external results file",
            **evaluated_classes(fmt, summary, source),
        }
        per_class = write_reports(out_dir, fmt, row, provenance, report)
        return {"row": row, "per_class": per_class, "provenance": provenance, "out_dir": out_dir, "summary": summary}


def check_nuscenes_results(path: Path, source) -> None:
    """What the devkit would only fail on with an AssertionError or KeyError, as one line naming the file:
    the layout, the samples of the split (all, and no others) and each box's fields."""
    try:
        results = json.loads(path.read_text())
    except ValueError as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(results, dict) or not isinstance(results.get("results"), dict) or "meta" not in results:
        raise DataError(
            f"{path}: not a nuScenes results file (a JSON object with 'meta' and 'results': "
            "{sample_token: [box, ...]})"
        )
    tokens = {key for _, key in source.entries}
    missing, extra = sorted(tokens - results["results"].keys()), sorted(results["results"].keys() - tokens)
    if missing or extra:
        raise DataError(
            f"{path}: the results must cover exactly the {len(tokens)} samples of split {source.split!r} "
            f"({len(missing)} missing, e.g. {missing[:1]}; {len(extra)} not in the split, e.g. {extra[:1]})"
        )
    fields = (
        "sample_token",
        "translation",
        "size",
        "rotation",
        "velocity",
        "detection_name",
        "detection_score",
        "attribute_name",
    )
    for token, boxes in results["results"].items():
        if not isinstance(boxes, list):
            raise DataError(f"{path}: results[{token!r}] is a {type(boxes).__name__}, not a list of boxes")
        for i, box in enumerate(boxes):
            lacking = [f for f in fields if not isinstance(box, dict) or f not in box]
            if lacking:
                raise DataError(f"{path}: box {i} of sample {token!r} lacks {', '.join(lacking)}")
            if box["detection_name"] not in CLASS_NAMES:
                raise DataError(
                    f"{path}: box {i} of sample {token!r} has detection_name {box['detection_name']!r}; "
                    f"valid: {', '.join(CLASS_NAMES)}"
                )
            problem = box_problem(box)
            if problem:
                raise DataError(f"{path}: box {i} of sample {token!r} has {problem}")
        if len(boxes) > MAX_BOXES_PER_SAMPLE:
            raise DataError(
                f"{path}: sample {token!r} has {len(boxes)} boxes; the devkit scores at most "
                f"{MAX_BOXES_PER_SAMPLE} per sample (keep the highest-scoring ones)"
            )


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def box_problem(box: dict) -> str | None:
    """What the devkit would stop on with a bare AssertionError (or score as nonsense) in one results box, as
    '<field> <value>: <what is valid>'; None if the box is fine."""
    import math

    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES

    for name, n, positive in (("translation", 3, False), ("size", 3, True), ("rotation", 4, False)):
        v = box[name]
        if not isinstance(v, list) or len(v) != n or not all(_number(x) and math.isfinite(x) for x in v):
            return f"{name} {v!r}: expected a list of {n} finite numbers"
        if positive and not all(x > 0 for x in v):
            return f"{name} {v!r}: expected [width, length, height] in metres, each > 0"
    if not any(box["rotation"]):
        return f"rotation {box['rotation']!r}: expected a unit quaternion [w, x, y, z], not all zeros"
    v = box["velocity"]
    if not isinstance(v, list) or len(v) != 2 or not all(_number(x) and not math.isinf(x) for x in v):
        return f"velocity {v!r}: expected a list of 2 numbers [vx, vy] in m/s (nan for unknown)"
    score = box["detection_score"]
    if not _number(score) or not math.isfinite(score):
        return f"detection_score {score!r}: expected a finite number"
    if not isinstance(score, float):
        return f"detection_score {score!r}: the devkit needs a float (write {float(score)!r})"
    if box["attribute_name"] not in ("", *ATTRIBUTE_NAMES):
        return f"attribute_name {box['attribute_name']!r}: valid: '', {', '.join(ATTRIBUTE_NAMES)}"
    return None
