"""Probe reports (ours, beyond the paper): ``reports/<name>.md`` (one row per knob value: each arm's metrics, the
gains, the stereo and mono depth errors), ``reports/<name>.csv`` (one row per run) and
``figures/<name>.png`` (the gain against the knob, seed noise as error bars)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import pandas as pd

from smv2d.report.ablation import (
    PERCENT,
    description_lines,
    measured_value,
    provenance_lines,
    save_figure,
    timing_lines,
    title_suffix,
)
from smv2d.report.metrics import _markdown
from smv2d.utils.io import atomic_write_text

if TYPE_CHECKING:  # annotations only: report/ formats what smv2d.ablation computed and never imports it
    from smv2d.ablation.runner import PlannedRow
    from smv2d.ablation.spec import ProbeSpec

DEPTH_ERRORS = {"stereo": "median_depth_err_stereo_correct_history", "mono": "median_depth_err_mono_correct_history"}
"""The diagnostics (``smv2d eval``) the probe reports beside the metrics: median depth errors (m) of the stereo
depth and of the mono prior on RoIs with a correct history."""


def _number(result: Mapping | None, key: str) -> float:
    value = (result or {}).get(key)
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def grouped(spec: ProbeSpec, rows: list[PlannedRow]) -> list[tuple[Any, dict[str, PlannedRow]]]:
    """(knob value, {arm label: its seed-0 run}) in the spec's order."""
    main = [r for r in rows if not r.is_noise]
    n = len(spec.arms)
    return [(v, {a.label: r for a, r in zip(spec.arms, main[i * n : (i + 1) * n])}) for i, v in enumerate(spec.values)]


def probe_frame(spec: ProbeSpec, rows: list[PlannedRow], results: Mapping[str, Mapping | None]) -> pd.DataFrame:
    knob = spec.knob.split(".")[-1]
    records = []
    for value, arms in grouped(spec, rows):
        rec: dict[str, Any] = {knob: value}
        for m in spec.metrics:
            for label, r in arms.items():
                rec[f"{m} {label}"] = round(measured_value(results.get(r.key), m), 2)
            for a, b in spec.gains:
                rec[f"{m} gain {a} - {b}"] = round(
                    measured_value(results.get(arms[a].key), m) - measured_value(results.get(arms[b].key), m), 2
                )
        for label, r in arms.items():
            stereo, mono = (_number(results.get(r.key), DEPTH_ERRORS[k]) for k in ("stereo", "mono"))
            if not math.isnan(stereo):
                rec[f"depth err. stereo / mono (m), {label}"] = f"{stereo:.2f} / {mono:.2f}"
        records.append(rec)
    return pd.DataFrame(records)


def plot_probe(
    spec: ProbeSpec,
    rows: list[PlannedRow],
    results: Mapping[str, Mapping | None],
    path: Path,
    title: str,
    noise: Mapping[str, float],
) -> Path:
    """One panel per metric: each gain against the knob (error bars: the seed noise of a difference of two runs,
    sqrt(2) x the base row's standard deviation); a last panel: the stereo and mono median depth errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = grouped(spec, rows)
    x = [float(v) for v, _ in groups]
    depth_arms = [
        a.label
        for a in spec.arms
        if any(not math.isnan(_number(results.get(g[a.label].key), DEPTH_ERRORS["stereo"])) for _, g in groups)
    ]
    panels = len(spec.metrics) + (1 if depth_arms else 0)
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.6), squeeze=False)
    for ax, m in zip(axes[0], spec.metrics):
        err = noise.get(m)
        for a, b in spec.gains:
            y = [measured_value(results.get(g[a].key), m) - measured_value(results.get(g[b].key), m) for _, g in groups]
            ax.errorbar(
                x, y, yerr=None if err is None else err * math.sqrt(2), marker="o", capsize=4, label=f"{a} - {b}"
            )
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set_xlabel(spec.knob)
        ax.set_ylabel(f"{m} gain" + (" (points)" if m in PERCENT else ""))
        ax.legend(fontsize=7)
    if depth_arms:
        ax = axes[0][-1]
        for label in depth_arms:
            for kind, style in (("stereo", "-o"), ("mono", "--s")):
                ax.plot(
                    x,
                    [_number(results.get(g[label].key), DEPTH_ERRORS[kind]) for _, g in groups],
                    style,
                    label=f"{kind} depth ({label} arm)",
                )
        ax.set_xlabel(spec.knob)
        ax.set_ylabel("median depth error (m), correct history")
        ax.legend(fontsize=7)
    return save_figure(fig, path, title)


def write_probe_report(
    spec: ProbeSpec,
    rows: list[PlannedRow],
    results: Mapping[str, Mapping | None],
    provenance: Mapping[str, Any],
    out_dir: Path,
    noise: Mapping[str, float],
    gain_lines: list[str],
) -> tuple[Path, Path, Path]:
    """``noise`` and ``gain_lines``: the seed noise and the gain verdicts ``smv2d.ablation.verdicts`` computed."""
    out_dir = Path(out_dir)
    frame = probe_frame(spec, rows, results)
    lines = [f"# Probe (ours, beyond the paper) {spec.name}: {spec.title}{title_suffix(rows, results)}", ""]
    comment = [line.lstrip("# ").rstrip() for line in spec.path.read_text().splitlines() if line.startswith("#")]
    lines += [" ".join(comment), ""] if comment else []
    lines += [
        f"Each row of the table trains every arm ({', '.join(a.label for a in spec.arms)}) with `{spec.knob}` "
        f"at that value; gains are arm minus arm on the same world. Spec: `ablations/{spec.path.name}`.",
        "",
    ]
    lines += description_lines(spec)
    lines += provenance_lines(rows, results, provenance)
    lines += ["## Table", "", _markdown(frame), ""]
    if noise:
        seeds = sorted({r.seed for r in rows if r.row.is_base})
        base = next(r.row.label for r in rows if r.row.is_base)
        lines += [
            f"Seed noise ({base} trained with seeds {', '.join(map(str, seeds))}; sample standard deviation): "
            + ", ".join(f"{m} +-{v:.2f}" for m, v in noise.items())
            + "; a gain is a difference of two runs, so its noise is about sqrt(2) times that (the plot's error "
            "bars). Gains under twice that are not meaningful.",
            "",
        ]
    else:
        lines += ["Seed noise: not measured in this profile.", ""]
    profile = str(provenance.get("profile", "")).split(":")[0]
    figure = plot_probe(
        spec,
        rows,
        results,
        out_dir / "figures" / f"{spec.name}.png",
        f"{spec.name}, profile {profile}: gains against {spec.knob}",
        noise,
    )
    lines += [f"![{spec.name}](figures/{figure.name})", ""]
    lines += [
        "## Verdicts on the gains",
        "",
        "Ours (no claim of the paper): each gain against zero, and its change across the knob, decided where it "
        "exceeds twice its noise.",
        "",
        *gain_lines,
        "",
    ]
    lines += timing_lines(rows, results)
    records = []
    for r in rows:
        res = dict(results.get(r.key) or {})
        value, _, arm = r.row.label.partition(" / ")
        records.append(
            {
                "probe": spec.name,
                "knob": spec.knob,
                "value": value.split("=", 1)[1],
                "arm": arm,
                "seed": r.seed,
                "noise_run": r.is_noise,
                "key": r.key,
                "status": "finished" if res else "missing",
                **{f"ours_{m}": measured_value(res or None, m) for m in spec.metrics},
                **{k: v for k, v in res.items()},
                "overrides": " ".join(r.row.overrides),
            }
        )
    md = atomic_write_text(out_dir / f"{spec.name}.md", "\n".join(lines))
    csv = atomic_write_text(out_dir / f"{spec.name}.csv", pd.DataFrame(records).to_csv(index=False))
    return md, csv, figure
