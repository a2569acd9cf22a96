"""`smv2d train | eval | ablate | bench | viz`."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from smv2d.cli.common import (
    DatarootOption,
    DatasetOption,
    SetOption,
    VersionOption,
    _data_overrides,
    console,
    resolve_config,
)


def check_writable(folder: Path, option: str) -> Path:
    from smv2d.utils.io import check_writable as check

    return check(folder, option)


def check_device(device: str, allow_auto: bool = True, here: bool = True) -> str:
    from smv2d.engine.dist import check_device as check

    return check(device, allow_auto, here)


def train(
    preset: str = typer.Argument(..., help="Preset name (smv2d config list) or a .toml config file."),
    overrides: Optional[List[str]] = SetOption,
    dataset: Optional[str] = DatasetOption,
    dataroot: Optional[Path] = DatarootOption,
    version: Optional[str] = VersionOption,
    work_dir: Optional[Path] = typer.Option(
        None, "--work-dir", help="Where checkpoints and logs go (default work_dirs/<name>/)."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from <work-dir>/latest.pth (exactly)."),
    pretrained: Optional[Path] = typer.Option(
        None, "--pretrained", help="Backbone weights (a local file; never downloaded)."
    ),
    device: str = typer.Option("auto", help="auto (CUDA if available), cuda or cpu."),
) -> None:
    """Train a preset or config file (AdamW, warm-up + cosine, checkpoints, exact resume, torchrun)."""
    from smv2d.engine.train import train as run

    extra = _data_overrides(dataset, dataroot, version) + ([f"model.pretrained={pretrained}"] if pretrained else [])
    cfg = resolve_config(preset, [*extra, *(overrides or [])])
    check_writable(work_dir or Path("work_dirs") / cfg.name, "--work-dir")  # (the device: Trainer, first thing)
    result = run(cfg, work_dir, resume, device)
    console.print(
        f"trained {result.iterations} iterations in {result.seconds / 60:.1f} min; checkpoint {result.checkpoint}"
    )


def evaluate(
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", "-c", help="A checkpoint written by smv2d train (e.g. work_dirs/NAME/latest.pth)."
    ),
    results: Optional[Path] = typer.Option(
        None,
        "--results",
        help="Instead of a checkpoint: score this results file (nuScenes results JSON or AV2 detections feather, e.g. another model's) on the dataset that --config and the --dataset/--dataroot/--version shortcuts name (one of them is needed).",
    ),
    dataset: Optional[str] = DatasetOption,
    dataroot: Optional[Path] = DatarootOption,
    version: Optional[str] = VersionOption,
    split: Optional[str] = typer.Option(None, help="Split to evaluate (default: the config's val_split)."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Output folder (default <checkpoint or results dir>/eval_<split>/)."
    ),
    report: bool = typer.Option(
        False, "--report", help="Also write our row into the paper's Table I (nuScenes) / III (AV2)."
    ),
    config: Optional[str] = typer.Option(
        None,
        "--config",
        help="Preset or .toml the checkpoint's model must match (with --results: whose [data] and [eval] sections are used).",
    ),
    overrides: Optional[List[str]] = SetOption,
    device: str = typer.Option("cpu", help="cpu or cuda."),
    stored_features: bool = typer.Option(
        False,
        "--stored-features",
        help="Ours (speed): a checkpoint with a frozen image stage and model.feature_cache_dir reads / writes its features there, as in training (the same detections; FPS not measured). What smv2d ablate does for the rows of tables without an FPS column.",
    ),
    only_2d: bool = typer.Option(
        False,
        "--2d",
        help="Only the 2D stage: the detector's COCO AP / AP50 / recall (pycocotools) per class and box height, of its raw detections and of the proposals the 3D stage receives; writes metrics_2d.csv/.md/.json. Without it they are printed beside the 3D metrics.",
    ),
) -> None:
    """Evaluate a checkpoint (or score a results file) with the official nuScenes / AV2 evaluators."""
    from smv2d.config import apply_overrides, from_dict
    from smv2d.engine.diagnostics import print_summary
    from smv2d.engine.evaluate import evaluate as run
    from smv2d.engine.evaluate import evaluate_results, evaluation_overrides, load_checkpoint
    from smv2d.report.metrics import print_metrics

    if (checkpoint is None) == (results is None):
        raise typer.BadParameter("give exactly one of --checkpoint and --results")
    if out is not None:
        check_writable(out, "--out")
    if results is not None:
        names_data = config or dataset or dataroot or any(o.strip().startswith("data.") for o in overrides or [])
        if not names_data:
            raise typer.BadParameter(
                f"{results}: say which dataset the results are scored against: --dataset nuscenes --dataroot DIR "
                "[--version V], --dataset av2 --dataroot DIR, --dataset synth / synth-av2 (the embedded worlds), "
                "or --config PRESET_OR_TOML (its [data] section)",
                param_hint="--results",
            )
        cfg = resolve_config(config or "synth-cpu", [*(overrides or []), *_data_overrides(dataset, dataroot, version)])
        result = evaluate_results(results, cfg, split, out, report=report)
        print_metrics(result["row"], result["per_class"], console)
        _print_categories(result["provenance"])
        console.print(f"metrics_summary.json, metrics.md and metrics.csv in {result['out_dir']}")
        return
    check_device(device, allow_auto=False)
    cfg = from_dict(load_checkpoint(checkpoint)["config"])
    # without --config, --set changes the checkpoint's own config (data, eval, and model settings that keep the
    # weights, e.g. an oracle); with --config it describes the config the checkpoint must match
    own = [] if config else list(overrides or [])
    data = apply_overrides(cfg, [*evaluation_overrides(cfg, own), *_data_overrides(dataset, dataroot, version)]).data
    requested = resolve_config(config, overrides) if config else None
    if only_2d:
        from smv2d.engine.eval2d import print_summary as print_2d
        from smv2d.engine.evaluate import evaluate_2d

        result = evaluate_2d(checkpoint, data, split, out, device=device, overrides=own)
        print_2d(result["summary"], console)
        console.print(f"metrics_2d.csv, metrics_2d.md and metrics_2d.json in {result['out_dir']}")
        return
    result = run(
        checkpoint,
        data,
        split,
        out,
        requested=requested,
        device=device,
        report=report,
        overrides=own,
        stored_features=stored_features,
    )
    print_metrics(result["row"], result["per_class"], console)
    _print_categories(result["provenance"])
    from smv2d.engine.eval2d import print_summary as print_2d

    print_2d(result["detection_2d"], console)
    print_summary(result["diagnostics"], console)
    console.print(f"results, metrics_summary.json, metrics.md and metrics.csv in {result['out_dir']}")


def _print_categories(provenance: dict) -> None:
    """AV2: which categories the mAP averages, and the annotated ones it leaves out (e.g. OFFICIAL_SIGNALER)."""
    if "not_scored" in provenance:
        console.print(
            f"AV2 categories: {provenance['categories']}; not scored: {provenance['not_scored']}", highlight=False
        )


def ablate(
    name: str = typer.Argument(
        ...,
        help="An ablation under ablations/ (the paper tables query, fusion, matching, region, detector; the probes, ours: probe_ego_speed, probe_moving, probe_new_objects, probe_occluders), all (the five tables), probes, or a spec .toml.",
    ),
    profile: str = typer.Option(
        "synthetic",
        "--profile",
        "-p",
        help="paper (nuScenes, 24 epochs; GPUs), synthetic (CPU, minutes per row) or smoke (CI, seconds per row).",
    ),
    overrides: Optional[List[str]] = SetOption,
    dataset: Optional[str] = DatasetOption,
    dataroot: Optional[Path] = DatarootOption,
    version: Optional[str] = VersionOption,
    jobs: int = typer.Option(
        1, "--jobs", "-j", min=1, help="Rows run in parallel (the CPU threads are shared out between them)."
    ),
    work_dir: Optional[Path] = typer.Option(
        None, "--work-dir", help="Where the rows' runs go (default work_dirs/ablate/<profile>/)."
    ),
    report_dir: Path = typer.Option(
        Path("reports"), "--report-dir", help="Where <name>.md / .csv and the plot are written."
    ),
    device: str = typer.Option("auto", help="Training device: auto, cuda or cpu."),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Print each row's resolved config diff and iteration count; run nothing."
    ),
    print_commands: bool = typer.Option(
        False,
        "--print-commands",
        help="Print one self-contained train && eval command line per row (for a cluster); run nothing.",
    ),
    collect: bool = typer.Option(False, "--collect", help="Only build the report from the finished work dirs."),
    allow_dirty: bool = typer.Option(
        False,
        "--allow-dirty",
        envvar="SMV2D_ALLOW_DIRTY",
        help="Run and report from a working tree with uncommitted changes (refused by default); its rows are "
        "marked '(dirty tree)'.",
    ),
) -> None:
    """Run an ablation (paper Tables IV-VIII): train + evaluate each row (cached), write reports/<name>.md/.csv."""
    from smv2d.ablation.ablate import ablate as run

    check_device(device, here=not (print_commands or dry_run))  # printed commands run elsewhere (a cluster's GPUs)
    run(
        name,
        profile,
        [*_data_overrides(dataset, dataroot, version), *(overrides or [])],
        work_dir,
        report_dir,
        jobs,
        device,
        dry_run,
        print_commands,
        collect,
        console,
        allow_dirty=allow_dirty,
    )


def ladder(
    preset: str = typer.Option(
        "synth-cpu", "--preset", help="Preset every rung starts from (its schedule is the ladder's)."
    ),
    overrides: Optional[List[str]] = SetOption,
    seeds: str = typer.Option(
        "0,1,2", "--seeds", help="Seeds of the rungs measured for noise (ours, mono queries); the others use the first."
    ),
    jobs: int = typer.Option(
        1, "--jobs", "-j", min=1, help="Rungs run in parallel (the CPU threads are shared out between them)."
    ),
    work_dir: Optional[Path] = typer.Option(
        None, "--work-dir", help="Where the rungs' runs go (default work_dirs/ladder/)."
    ),
    report_dir: Path = typer.Option(
        Path("reports"), "--report-dir", help="Where stereo_ladder.md / .csv and the plot are written."
    ),
    device: str = typer.Option("auto", help="Training device: auto, cuda or cpu."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print each rung's overrides; run nothing."),
    collect: bool = typer.Option(
        False,
        "--collect",
        help="Only build the report from the finished work dirs "
        "(and the finished runs of the report's CSV with the same config hash).",
    ),
    only: Optional[List[str]] = typer.Option(
        None, "--only", help="Train only this rung (repeatable), e.g. --only ours; the report still lists every rung."
    ),
) -> None:
    """The temporal-stereo oracle ladder (ours): oracles -> none -> paper / released variants, with diagnostics."""
    from smv2d.ablation.ladder import ladder as run

    check_device(device)
    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise typer.BadParameter(
            f"{seeds!r}: give comma-separated integers, e.g. 0,1,2", param_hint="--seeds"
        ) from None
    run(preset, list(overrides or []), seed_list, work_dir, report_dir, jobs, device, dry_run, collect, console, only)


def bench(
    preset: str = typer.Argument(..., help="Preset name or .toml config whose model is measured."),
    overrides: Optional[List[str]] = SetOption,
    device: str = typer.Option("cpu", help="cpu or cuda."),
    image_size: Optional[str] = typer.Option(
        None, "--image-size", help="Input WxH, e.g. 704x256 (sets data.image_size)."
    ),
    warmup: int = typer.Option(1, "--warmup", help="Frames run before timing starts."),
    iters: int = typer.Option(20, "--iters", help="Timed frames (median and spread over these)."),
    rois: int = typer.Option(300, "--rois", help="RoIs per frame given to the 3D stage."),
    compare: Optional[str] = typer.Option(
        None,
        "--compare",
        help="Extra variants, comma-separated: preset names or overrides joined by + (model.query=mono+model.fusion=avg).",
    ),
    sweep: bool = typer.Option(
        True,
        "--sweep/--no-sweep",
        help="Also measure RoI vs dense stereo cost volumes over image sizes, strides and RoI counts.",
    ),
    out: Path = typer.Option(Path("reports"), "--out", help="Folder for bench.md, bench.csv and the scaling plot."),
    train_step: bool = typer.Option(
        False,
        "--train-step",
        help="Instead: profile the preset's training iteration "
        "(phases + torch.profiler operators; writes train_profile.md / .json on the CPU).",
    ),
    train_baseline: Optional[Path] = typer.Option(
        None,
        "--train-baseline",
        help="With --train-step: an earlier train_profile.json to compare against (its columns and the speed-up).",
    ),
    full_size: bool = typer.Option(
        False,
        "--full-size",
        help="Instead: the full-size dry run: train 2 iterations "
        "and evaluate 2 samples of the preset on a 1600x900 synthetic world; writes "
        "dry_run_<preset>.json and dry_run.md (time and peak memory).",
    ),
    work_dir: Path = typer.Option(
        Path("work_dirs/dry_run"), "--work-dir", help="With --full-size: where its world and runs go."
    ),
    train_iters: int = typer.Option(
        2, "--train-iters", min=1, help="With --full-size: training iterations (it/s over them)."
    ),
) -> None:
    """Measure speed and memory, per module, and RoI-level against dense stereo (writes reports/bench.md/.csv)."""
    from smv2d.bench.run import bench as run

    if train_step and full_size:
        raise typer.BadParameter(
            "--train-step (profile one training iteration) and --full-size (the full-size dry run) are two "
            "measurements: give one of them per `smv2d bench`",
            param_hint="--full-size",
        )
    if train_baseline is not None and not train_step:
        raise typer.BadParameter(
            "is compared with --train-step's profile: add --train-step", param_hint="--train-baseline"
        )
    check_device(device, allow_auto=False)
    check_writable(out, "--out")
    extra = [f"data.image_size={image_size}"] if image_size else []
    cfg = resolve_config(preset, [*extra, *(overrides or [])])
    if train_step:
        _train_step(cfg, iters, warmup, train_baseline, out)
        return
    if full_size:
        from smv2d.bench.dry_run import full_size_dry_run, write_dry_run

        check_writable(work_dir, "--work-dir")
        result = full_size_dry_run(cfg, work_dir, device, train_iters, log=lambda m: console.print(m, highlight=False))
        files = write_dry_run(result, out)
        console.print(
            f"{cfg.name}: {result['s_per_iteration']} s per training iteration, eval {result['eval_s']} s, "
            f"peak memory {result['peak_rss_mb']} MB; report {files['md']}"
        )
        return
    result = run(
        cfg,
        device,
        iters,
        warmup,
        rois,
        (compare or "").split(","),
        sweep,
        out,
        log=lambda m: console.print(m, highlight=False),
    )
    r = result["ratios"]
    console.print(
        f"FPS full {r['fps_full']:.2f}, 3D stage {r['fps_3d']:.2f}; stereo overhead (3D stage) "
        f"{100 * r.get('stereo_overhead_3d', float('nan')):+.1f} %; report {result['files']['md']}"
    )


def _train_step(cfg, iters: int, warmup: int, baseline_path: Optional[Path], out: Path) -> None:
    import json

    from smv2d.bench.train_step import profile_train_step, write_train_profile
    from smv2d.errors import ConfigError

    baseline = None
    if baseline_path is not None:
        try:
            baseline = json.loads(Path(baseline_path).read_text())
            baseline["phases"], baseline["provenance"]  # noqa: B018  (the fields the report reads)
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConfigError(
                f"--train-baseline {baseline_path}: not a train_profile.json written by "
                f"`smv2d bench --train-step` ({type(e).__name__}: {e})"
            ) from None
    result = profile_train_step(cfg, iters, max(warmup, 3), log=lambda m: console.print(m, highlight=False))
    files = write_train_profile(result, out, baseline)
    console.print(f"{result['it_per_s']:.2f} it/s (mean of {iters}); report {files['md']}")


def viz(
    checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help="A checkpoint written by smv2d train."),
    sample: Optional[List[int]] = typer.Option(None, "--sample", help="Sample index in the split (repeatable)."),
    first: int = typer.Option(1, "--first", min=1, help="Render the first N samples when --sample is not given."),
    split: Optional[str] = typer.Option(None, help="Split (default: the config's val_split)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the PNGs (default <checkpoint dir>/figures/)."),
) -> None:
    """Render camera views with 3D boxes, the BEV, query locations, training curves and per-class AP."""
    from smv2d.viz.render import render

    if out is not None:
        check_writable(out, "--out")
    paths = render(checkpoint, out, sample or list(range(first)), split)
    for p in paths:
        console.print(str(p))
