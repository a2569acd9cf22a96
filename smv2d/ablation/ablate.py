"""The `smv2d ablate` job: plan -> (dry run | print commands | run | collect) -> reports."""

from __future__ import annotations

import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from smv2d.ablation.profiles import get_profile
from smv2d.ablation.runner import (
    AblationError,
    all_runs,
    dry_run_lines,
    measure_train_step_memory,
    plan,
    read_result,
    recorded_wall_times,
    run,
    time_fps_alone,
    warm_starts_of,
    write_row_configs,
)
from smv2d.ablation.spec import ProbeSpec, ablations_dir, load_specs
from smv2d.ablation.verdicts import decide, gain_verdicts, seed_noise, verdicts
from smv2d.engine.checkpoint import git_commit
from smv2d.report.ablation import table_frame, update_index, write_report
from smv2d.report.metrics import _fmt
from smv2d.report.probe import probe_frame, write_probe_report
from smv2d.utils.io import check_writable


def ablate(
    name: str,
    profile_name: str = "synthetic",
    overrides: list[str] | None = None,
    work_dir: Path | None = None,
    report_dir: Path = Path("reports"),
    jobs: int = 1,
    device: str = "auto",
    dry_run: bool = False,
    print_commands: bool = False,
    collect: bool = False,
    console: Console | None = None,
    progress: bool = True,
    allow_dirty: bool = False,
) -> dict[str, Any]:
    console = console or Console()
    profile = get_profile(profile_name)
    specs = load_specs(name)
    work_root = Path(work_dir or Path("work_dirs") / "ablate" / profile.name)
    plans = plan(specs, profile, list(overrides or []), work_root)
    if dry_run:
        for line in dry_run_lines(plans, profile):
            console.print(line, highlight=False, markup=False, soft_wrap=True)
        return {"plans": plans}
    if print_commands:  # the warm start (if any) first: the rows load its checkpoint
        for r in all_runs(plans).values():
            console.print(r.shell(device), highlight=False, markup=False, soft_wrap=True)
        return {"plans": plans}

    check_writable(report_dir, "--report-dir")  # before any row trains
    if not collect:
        check_writable(work_root, "--work-dir")
    commit = git_commit()
    if commit.endswith("+dirty") and not allow_dirty:  # before any row trains: a row must name the code it ran
        raise AblationError(
            f"the working tree has uncommitted changes outside reports/ (commit {commit}): commit them, or pass "
            "--allow-dirty to write the report anyway with its rows marked '(dirty tree)'"
        )
    start = time.perf_counter()
    failures: list[AblationError] = []
    if not collect:
        write_row_configs(plans)
        unique = all_runs(plans)
        columns = [
            TextColumn("[bold]ablate {task.fields[what]}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[status]}"),
        ]
        with Progress(*columns, console=console, disable=not progress) as bar:
            task = bar.add_task("rows", total=len(unique), what=f"{name} ({profile.name})", status="")

            def on_update(event: str, row, detail: str) -> None:
                label = f"{row.spec}: {row.row.label}" + (f" seed {row.seed}" if row.is_noise else "")
                if event in ("cached", "done", "failed"):
                    bar.advance(task)
                bar.update(task, status=f"{event} {label} {detail}"[:90])
                if event != "start":
                    bar.console.print(f"{event:>6}  {label}  {detail}", highlight=False, markup=False)

            # the rows' times as the committed reports measured them (then this invocation's report dir's)
            expected = {**recorded_wall_times(ablations_dir().parent / "reports"), **recorded_wall_times(report_dir)}
            failures = run(plans, jobs, device, on_update, expected)
            time_fps_alone(
                [r for s in specs if "FPS" in getattr(s, "metrics", ()) for r in plans[s.name]],
                profile.fps_frames,
                device,
                on_update,
            )
            measure_train_step_memory(
                [r for s in specs if "Memory" in getattr(s, "metrics", ()) for r in plans[s.name]], device, on_update
            )

    results = {r.key: read_result(r) for rows in plans.values() for r in rows}
    dirty_rows = [
        f"{r.spec}: {r.row.label}"
        for rows in plans.values()
        for r in rows
        if str((results[r.key] or {}).get("trained_at_commit", "")).endswith("+dirty")
    ]
    if dirty_rows and not allow_dirty:
        raise AblationError(
            f"{len(dirty_rows)} finished row(s) were trained from a dirty tree ({', '.join(dirty_rows[:3])}"
            f"{', ...' if len(dirty_rows) > 3 else ''}): retrain them from a commit (delete their work dirs), or "
            "pass --allow-dirty to mark them '(dirty tree)' in the report"
        )
    command = (
        "smv2d " + shlex.join(sys.argv[1:])
        if Path(sys.argv[0]).name == "smv2d"
        else f"smv2d ablate {name} --profile {profile.name}"
    )
    provenance = {
        "commit": commit,
        "command": command,
        "profile": f"{profile.name}: {profile.description}",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "wall time of this invocation (min)": (
            "- (--collect: rebuilt from finished rows; their times below)"
            if collect
            else round((time.perf_counter() - start) / 60, 2)
        ),
        "work dir": str(work_root),
    }
    # the verdicts of every table of this invocation are one family: Holm's correction runs over all their claims
    found_by_spec = {
        s.name: verdicts(s, plans[s.name], results, seed_noise(plans[s.name], results, s.metrics))
        for s in specs
        if not isinstance(s, ProbeSpec)
    }
    decide([v for found in found_by_spec.values() for v in found])
    written = []
    for spec in specs:
        rows = plans[spec.name]
        provenance = {**provenance, "image stage": image_stage(rows)}
        if isinstance(spec, ProbeSpec):
            noise = seed_noise(rows, results, spec.metrics)
            gains = gain_verdicts(spec, probe_frame(spec, rows, results), noise)
            paths = write_probe_report(spec, rows, results, provenance, report_dir, noise, gains)
            written.append((spec, profile.name))
            _print_table(console, f"Probe (ours): {spec.title}", probe_frame(spec, rows, results), ())
        else:
            noise = seed_noise(rows, results, spec.metrics)
            found = found_by_spec[spec.name]
            paths = write_report(spec, rows, results, provenance, report_dir, noise, found)
            written.append((spec, profile.name, found))
            _print_table(
                console, f"{spec.paper_table.title}: {spec.title}", table_frame(spec, rows, results), spec.label_columns
            )
        console.print(f"wrote {paths[0]}, {paths[1]}, {paths[2]}", highlight=False)
    update_index(report_dir, written)
    missing = [f"{r.spec}: {r.row.label}" for rows in plans.values() for r in rows if results[r.key] is None]
    if failures or missing:
        detail = "; ".join(str(f) for f in failures) or f"not finished: {', '.join(missing)}"
        raise AblationError(
            f"{len(missing)} row(s) have no results ({detail}); the report shows them as nan. "
            "Run the same command again to retry them (finished rows are cached)."
        )
    return {"plans": plans, "results": results}


def image_stage(rows) -> str:
    """The provenance line saying where the rows' backbone + FPN (and 2D detector) come from."""
    warms = warm_starts_of(rows)
    if not warms:
        return "trained by every row (from scratch or the row's model.pretrained)"
    parts = []
    for warm in warms:
        measured = read_result(warm)
        score = (
            f"; that run itself: mAP {measured['mAP']:.4f}, NDS {measured['NDS']:.4f}"
            if measured and "mAP" in measured and "NDS" in measured
            else ""
        )
        parts.append(
            f"warm start {warm.key} (detector {warm.cfg.model.detector}: {warm.preset} + "
            f"{' '.join(warm.row_diff) or 'no change'}, seed {warm.seed}){score}"
        )
    return (
        "ours: frozen with its 2D detector, loaded from one shared run per detector: "
        + "; ".join(parts)
        + "; the rows train the 3D stage"
    )


def _print_table(console: Console, title: str, frame, label_columns) -> None:
    table = Table(title=title)
    for c in frame.columns:
        table.add_column(c, justify="left" if c in label_columns else "right")
    for _, rec in frame.iterrows():
        table.add_row(*(_fmt(v) for v in rec.tolist()))
    console.print(table)
