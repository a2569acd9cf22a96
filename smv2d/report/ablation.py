"""Ablation reports: ``reports/<name>.md`` laid out like the paper's table (the paper's values and ours side by
side), ``reports/<name>.csv`` (one row per run, every metric, the seed), a bar plot per table, and the index in
``reports/README.md``."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import pandas as pd

from smv2d.report.metrics import ORACLE_WORDING, _fmt, _markdown, oracle_title_suffix
from smv2d.utils.io import atomic_path, atomic_write_text

if TYPE_CHECKING:  # annotations only: report/ formats what smv2d.ablation computed and never imports it
    from smv2d.ablation.runner import PlannedRow
    from smv2d.ablation.spec import AblationSpec

PERCENT = ("mAP", "NDS")
"""Metrics the evaluator gives as fractions and the paper's ablation tables print as percentages."""
UNITS = {"Memory": " MiB", "FPS": ""}
MEASURED_HOW = {
    "Memory": "Memory (ours) is the allocator's peak of one training step of the row's model in MiB, as `smv2d "
    "bench` measures it (CUDA max allocated on a GPU, the profiler's allocation events on a CPU; two frames of the "
    "small synthetic world, 300 fixed proposals, forward + backward); where the csv has `Memory_process`, that is "
    "the training process's peak (CUDA max allocated, or the peak RSS on a CPU, which includes the data pipeline, "
    "the caches and the weights).",
    "FPS": "FPS (ours) is the evaluation's frames per second of the full pipeline (batch 1, the eval device); where "
    "the csv has `FPS_concurrent`, FPS was measured again once every row had run, alone on the machine, over "
    "the profile's `fps_frames` validation frames, and `FPS_concurrent` is the evaluation's own (other rows "
    "running).",
}
INDEX_BEGIN, INDEX_END = "<!-- ablations:begin -->", "<!-- ablations:end -->"


def ours_column(metric: str) -> str:
    """The table's column of our measured ``metric``, with its unit where it has one ('Memory (ours, MiB)')."""
    return f"{metric} (ours{', ' + UNITS[metric].strip() if UNITS.get(metric) else ''})"


def measured_value(result: Mapping[str, Any] | None, metric: str) -> float:
    """A spec metric from a row's result, in the paper's unit (percent for mAP / NDS, MiB, FPS)."""
    if result is None:
        return float("nan")
    key = "CDS" if metric == "NDS" and "NDS" not in result and "CDS" in result else metric
    value = result.get(key, float("nan"))
    value = float("nan") if value is None else float(value)
    return 100 * value if metric in PERCENT else value


VERDICT_NOISE_FACTOR = 2.0
"""A claimed ordering is decided when the two rows differ by at least this many seed standard deviations."""


def table_frame(spec: AblationSpec, rows: list[PlannedRow], results: Mapping[str, Mapping | None]) -> pd.DataFrame:
    """The paper's layout: its label columns, then per metric the paper's value and ours (noise runs left out)."""
    records = []
    for r in rows:
        if r.is_noise:
            continue
        runs = [x for x in rows if x.row.label == r.row.label]  # the row's seeds: the table shows their mean
        rec = {c: r.row.paper.get(c, r.row.label if c == spec.label_columns[0] else "") for c in spec.label_columns}
        if str((results.get(r.key) or {}).get("trained_at_commit", "")).endswith("+dirty"):  # --allow-dirty
            rec[spec.label_columns[0]] = f"{rec[spec.label_columns[0]]} (dirty tree)"
        for m in spec.metrics:
            rec[f"{m} (paper)"] = r.row.paper.get(m)
            values = [measured_value(results.get(x.key), m) for x in runs]
            values = [v for v in values if not math.isnan(v)]
            rec[ours_column(m)] = round(sum(values) / len(values), 2) if values else float("nan")
        rec["seeds"] = len(runs)
        rec["default"] = "yes" if r.row.is_base else ""
        records.append(rec)
    return pd.DataFrame(records)


def csv_frame(
    spec: AblationSpec, rows: list[PlannedRow], results: Mapping[str, Mapping | None], profile: str
) -> pd.DataFrame:
    records = []
    for r in rows:
        res = dict(results.get(r.key) or {})
        rec = {
            "table": spec.paper_table.title,
            "ablation": spec.name,
            "row": r.row.label,
            "default": r.row.is_base,
            "seed": r.seed,
            "noise_run": r.is_noise,
            "profile": profile,
            "key": r.key,
            "status": "finished" if results.get(r.key) else "missing",
        }
        rec.update({f"paper_{m}": r.row.paper.get(m) for m in spec.metrics})
        rec.update({f"ours_{m}": measured_value(results.get(r.key), m) for m in spec.metrics})
        rec.update({k: v for k, v in res.items() if k not in rec})
        rec["overrides"] = " ".join(o for o in r.row.overrides)
        records.append(rec)
    return pd.DataFrame(records)


def plot(
    spec: AblationSpec, frame: pd.DataFrame, path: Path, title: str, noise: Mapping[str, float] | None = None
) -> Path:
    """Bars = ours (with the seed noise as error bars where measured), one panel per metric; the paper's values
    as diamonds on a second axis (other data, other scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [
        " / ".join(str(frame.iloc[i][c]) for c in spec.label_columns if str(frame.iloc[i][c]))
        for i in range(len(frame))
    ]
    fig, axes = plt.subplots(
        1, len(spec.metrics), figsize=(3.2 + 1.1 * len(frame) * len(spec.metrics), 3.6), squeeze=False
    )
    for ax, m in zip(axes[0], spec.metrics):
        ours = frame[ours_column(m)].astype(float).fillna(0.0)
        err = (noise or {}).get(m)
        ax.bar(range(len(frame)), ours, color="#4c72b0", yerr=err, capsize=4 if err else 0)
        ax.set_xticks(range(len(frame)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(f"{m} ours" + (" (%)" if m in PERCENT else UNITS.get(m, "")))
        paper = pd.to_numeric(frame[f"{m} (paper)"], errors="coerce")
        if paper.notna().any():
            twin = ax.twinx()
            twin.plot(range(len(frame)), paper, "D", color="#dd8452", label="paper (nuScenes val)")
            twin.set_ylabel(f"{m} paper", color="#dd8452")
        ax.set_title(m)
    return save_figure(fig, path, title)


def save_figure(fig, path: Path, title: str) -> Path:
    """Title, layout, written atomically as a PNG (a report's figure), closed."""
    import matplotlib.pyplot as plt

    fig.suptitle("\n".join(textwrap.wrap(title, width=int(fig.get_figwidth() * 14))), fontsize=9)  # ~14 chars / inch
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def title_suffix(rows: list[PlannedRow], results: Mapping[str, Mapping | None]) -> str:
    """ " (oracle proposals)" etc. for a report title, from the detectors the rows measured on."""
    return oracle_title_suffix((results.get(r.key) or {}).get("detector") for r in rows)


def provenance_lines(
    rows: list[PlannedRow], results: Mapping[str, Mapping | None], provenance: Mapping[str, Any]
) -> list[str]:
    """The Provenance section (commit, command, profile, date, and the dataset / detector / device the rows
    measured on), with the oracle and synthetic-world warnings where they apply."""
    measured = [results.get(r.key) for r in rows if results.get(r.key)]
    # the rows' own training commits too: a report rebuilt with --collect at a later commit still names them
    fields = {
        "dataset": "dataset",
        "detector": "detector",
        "device": "device",
        "trained_at_commit": "rows trained at commit",
    }
    found = {label: sorted({str(m.get(k)) for m in measured if m.get(k) is not None}) for k, label in fields.items()}
    prov = {**provenance, **{k: ", ".join(v) or "-" for k, v in found.items()}}
    lines = [
        "## Provenance",
        "",
        _markdown(pd.DataFrame({"Field": list(prov), "Value": [_fmt(v) for v in prov.values()]})),
        "",
    ]
    if "oracle" in found["detector"]:
        lines += [f"Rows with detector `oracle` use {ORACLE_WORDING}: 3D-only numbers.", ""]
    if any("synth" in d.lower() for d in found["dataset"]):
        lines += [
            "**Measured on the synthetic world: our numbers are not comparable with the paper's; only the "
            "ordering of rows can be compared, and only where it exceeds the seed noise.**",
            "",
        ]
    return lines


def description_lines(spec) -> list[str]:
    """The spec's ``description`` (what a reader must know about its rows), as a paragraph; none: nothing."""
    text = spec.description.strip()
    return [text, ""] if text else []


def timing_lines(rows: list[PlannedRow], results: Mapping[str, Mapping | None]) -> list[str]:
    timing = [
        (r.row.label + (f" (seed {r.seed})" if r.is_noise else ""), (results.get(r.key) or {}).get("wall_s"))
        for r in rows
    ]
    return [
        "## Wall time per row",
        "",
        _markdown(
            pd.DataFrame(
                {
                    "Row": [t[0] for t in timing],
                    "Wall time (min)": ["-" if t[1] is None else f"{t[1] / 60:.1f}" for t in timing],
                }
            )
        ),
        "",
        "Rows shared with another spec (the same resolved config) ran once; their time appears in each.",
        "",
    ]


def write_report(
    spec: AblationSpec,
    rows: list[PlannedRow],
    results: Mapping[str, Mapping | None],
    provenance: Mapping[str, Any],
    out_dir: Path,
    noise: Mapping[str, float],
    found: list[dict[str, Any]],
) -> tuple[Path, Path, Path]:
    """``<out_dir>/<name>.md``, ``.csv`` and ``figures/ablation_<name>.png``; returns their paths. ``noise`` and
    ``found``: the seed noise and the verdicts that ``smv2d.ablation.verdicts`` computed for these rows."""
    out_dir = Path(out_dir)
    table = spec.paper_table
    frame = table_frame(spec, rows, results)
    lines = [
        f"# {table.title} ({spec.name}): {spec.title}{title_suffix(rows, results)}",
        "",
        f"Paper caption: {table.caption}",
        "",
        "Columns marked **(paper)** are the paper's published numbers (nuScenes val, their hardware), transcribed "
        "from the tex, not measured here. Columns marked **(ours)** were measured by this project in the run "
        'described below. "default" marks the paper\'s own configuration.',
        "",
    ]
    lines += description_lines(spec)
    lines += provenance_lines(rows, results, provenance)
    lines += ["## Table", "", _markdown(frame), ""]
    lines += [MEASURED_HOW[m] for m in spec.metrics if m in MEASURED_HOW] + (
        [""] if set(spec.metrics) & set(MEASURED_HOW) else []
    )
    if noise:
        seeds = sorted({r.seed for r in rows if r.row.measures_noise})
        lines += [
            f"Seed noise (the {noise_row_name(rows)} trained with seeds {', '.join(map(str, seeds))}; sample standard "
            "deviation): "
            + ", ".join(f"{m} +-{v:.2f}" for m, v in noise.items())
            + ". Differences between rows smaller than twice this are not meaningful.",
            "",
        ]
    else:
        lines += ["Seed noise: not measured in this profile.", ""]
    lines += timing_lines(rows, results)
    profile = str(provenance.get("profile", "")).split(":")[0]
    figure = plot(
        spec,
        frame,
        out_dir / "figures" / f"ablation_{spec.name}.png",
        f"{table.title} ({spec.name}), profile {profile}: bars = ours (seed noise as error bars), "
        "diamonds = paper (nuScenes val)",
        noise,
    )
    lines += [f"![{table.title}](figures/{figure.name})", ""]
    lines += verdict_lines(found)
    md = atomic_write_text(out_dir / f"{spec.name}.md", "\n".join(lines))
    csv = atomic_write_text(
        out_dir / f"{spec.name}.csv", csv_frame(spec, rows, results, str(provenance.get("profile"))).to_csv(index=False)
    )
    return md, csv, figure


def noise_row_name(rows: list[PlannedRow]) -> str:
    """How a report names the row whose seeds measure the noise: "default row" where it is the paper's default."""
    row = next((r.row for r in rows if r.row.measures_noise), None)
    return "default row" if row is None or row.is_base else f"{row.label} row"


def _p(value: float | None) -> str:
    return "-" if value is None else ("< 0.001" if value < 0.001 else f"{value:.3f}")


def _interval(v: Mapping[str, Any]) -> str:
    lo, hi = v["ci"]
    return "-" if math.isnan(lo) else f"{v['difference']:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def verdict_lines(found: list[dict[str, Any]]) -> list[str]:
    """The report's closing section: one line per claimed ordering, with its seeds, rule, interval and verdict."""
    if not found:
        return []
    lines = [
        "## Verdicts on the paper's orderings",
        "",
        "Per claim: the two rows' means over the seeds both were trained with (paired by seed: the rows share the "
        "warm start), the mean paired difference with its 95 % confidence interval (t, n - 1 degrees of freedom), "
        "and the verdict by the rule on its line. reproduced / reversed: the paired t-test's Holm-adjusted p < 0.05, "
        "the difference in the claimed / the opposite direction; equivalent: the two one-sided tests (TOST) put it "
        "within the margin (Holm-adjusted p < 0.05); undecided: neither, with the paired seeds that would decide it "
        "at the measured mean and spread.",
        "",
    ]
    for v in found:
        seeds = ", ".join(map(str, v.get("paired_seeds", []))) or "none"
        equivalence = (
            f", TOST p {_p(v['p_equivalence_holm'])} (Holm)" if v.get("p_equivalence_holm") is not None else ""
        )
        needed = ""
        if v["verdict"] == "undecided" or v["verdict"].startswith("undecided ("):
            needed = (
                f"; would be decided with {v['seeds_needed']} paired seeds"
                if v.get("seeds_needed")
                else "; not decided within 50 paired seeds at this spread"
            )
        lines.append(
            f"- {v['claim']}: **{v['verdict']}** ({v['a']:.2f} vs {v['b']:.2f}, seeds {seeds}; difference "
            f"{_interval(v)}; t-test p {_p(v.get('p_difference_holm'))} (Holm){equivalence}; rule: {v['rule']}{needed})"
        )
    return lines + [""]


def _roman(numeral: str) -> int:
    """'VIII' -> 8 (the index is ordered by the paper's table numbers); not a numeral -> a large number."""
    values = {"I": 1, "V": 5, "X": 10, "L": 50}
    if not numeral or any(c not in values for c in numeral):
        return 10**6
    total = 0
    for c, nxt in zip(numeral, numeral[1:] + " "):
        total += -values[c] if values.get(nxt, 0) > values[c] else values[c]
    return total


VERDICTS_BEGIN, VERDICTS_END = "<!-- verdicts:begin -->", "<!-- verdicts:end -->"


def _between(text: str, begin: str, end: str, heading: str) -> tuple[str, str, str]:
    """(before, block, after) around the marked block; a missing block goes at the end under ``heading``."""
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        block, tail = rest.split(end, 1)
        return head, block, tail
    return text.rstrip("\n") + f"\n\n{heading}\n\n", "", "\n"


def update_index(out_dir: Path, entries: list[tuple]) -> Path:
    """Insert / refresh the ablation lines of ``reports/README.md`` (between markers; the rest is kept), and the
    table of every claimed ordering's verdict (entries: (spec, profile[, verdicts])); other tables' lines stay."""
    path = Path(out_dir) / "README.md"
    text = path.read_text() if path.exists() else "# Reports\n"
    head, block, tail = _between(text, INDEX_BEGIN, INDEX_END, "## Ablations (paper Tables IV-VIII) and probes (ours)")
    existing: dict[str, str] = {}
    for line in block.splitlines():
        if line.startswith(("- [Table", "- [Probe")):
            existing[line.split("](", 1)[1].split(".md", 1)[0]] = line
    for spec, profile, *_ in entries:
        if spec.table is None:  # a probe (ours): listed after the paper's tables
            existing[spec.name] = (
                f"- [Probe (ours): {spec.title}]({spec.name}.md) "
                f"([csv]({spec.name}.csv), [plot](figures/{spec.name}.png)), profile {profile}"
            )
            continue
        existing[spec.name] = (
            f"- [{spec.paper_table.title}: {spec.title}]({spec.name}.md) "
            f"([csv]({spec.name}.csv), [plot](figures/ablation_{spec.name}.png)), profile {profile}"
        )
    order = sorted(existing, key=lambda n: (_roman(existing[n].split("[Table ", 1)[-1].split(":", 1)[0]), n))
    text = f"{head}{INDEX_BEGIN}\n" + "\n".join(existing[n] for n in order) + f"\n{INDEX_END}{tail}"
    found = [e for e in entries if len(e) > 2 and e[2]]
    if not found:
        return atomic_write_text(path, text)
    head, block, tail = _between(text, VERDICTS_BEGIN, VERDICTS_END, "## Verdicts on the paper's orderings")
    rows: dict[tuple[str, str], str] = {}
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 7 and cells[0].startswith("[Table"):
            rows[(cells[0], cells[1])] = line
    for spec, profile, claims in found:
        table = f"[{spec.paper_table.title}]({spec.name}.md)"
        for key in [k for k in rows if k[0] == table]:
            del rows[key]
        for v in claims:
            rows[(table, v["claim"])] = (
                f"| {table} | {v['claim']} | {v['a']:.2f} | {v['b']:.2f} | {_interval(v)} | {v['seeds']} "
                f"| **{v['verdict']}** | {profile} |"
            )
    order = sorted(rows, key=lambda k: (_roman(k[0].split("[Table ", 1)[-1].split("]", 1)[0]), k[0]))
    lines = [
        "| table | claimed ordering (paper) | ours: first row | ours: second row | difference [95 % CI] | paired seeds "
        "| verdict | profile |",
        "|---|---|---|---|---|---|---|---|",
        *(rows[k] for k in order),
    ]
    return atomic_write_text(path, f"{head}{VERDICTS_BEGIN}\n" + "\n".join(lines) + f"\n{VERDICTS_END}{tail}")
