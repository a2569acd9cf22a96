"""Our measured metrics as flat rows, written as markdown + CSV with their provenance, and beside the paper.

Values are rendered exactly as given (Python's shortest repr for floats, no rounding); a metric missing from
the input is an empty cell, never 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np
import pandas as pd

from smv2d.report.paper import TABLE_I, TABLE_III, PaperTable
from smv2d.utils.io import atomic_write_text

ORACLE_WORDING = "oracle 2D proposals (projected GT)"


def oracle_title_suffix(detectors) -> str:
    """What a report's title adds when its runs used the oracle detector: " (oracle proposals)" when all did,
    " (some rows on oracle proposals)" when some did, nothing when none did (or none is known)."""
    known = {str(d) for d in detectors if d is not None}
    if "oracle" not in known:
        return ""
    return " (oracle proposals)" if known == {"oracle"} else " (some rows on oracle proposals)"


PROVENANCE_FIELDS = ("dataset", "split", "preset", "detector", "checkpoint", "commit", "device", "date", "fps")
_NUS_TP = {"mATE": "trans_err", "mASE": "scale_err", "mAOE": "orient_err", "mAVE": "vel_err", "mAAE": "attr_err"}


def nuscenes_summary_row(metrics_summary: Mapping[str, Any]) -> dict[str, Any]:
    """Flatten the devkit's metrics_summary: mAP, NDS, mATE..mAAE and AP/<class> (None where absent)."""
    tp = metrics_summary.get("tp_errors") or {}
    row = {"mAP": metrics_summary.get("mean_ap"), "NDS": metrics_summary.get("nd_score")}
    row.update({k: tp.get(v) for k, v in _NUS_TP.items()})
    row.update({f"AP/{c}": ap for c, ap in (metrics_summary.get("mean_dist_aps") or {}).items()})
    return row


def av2_summary_row(summary: Mapping[str, Any]) -> dict[str, Any]:
    """Flatten ``evaluate_av2``'s summary: mAP, CDS, mATE, mASE, mAOE and AP/<category>."""
    row = {k: summary.get(k) for k in ("mAP", "CDS", "mATE", "mASE", "mAOE")}
    row.update({f"AP/{c}": ap for c, ap in (summary.get("per_category_AP") or {}).items()})
    return row


def _fmt(value: Any) -> str:
    """As printed in markdown and on the console: a float with more than 4 decimals at 4, as the devkits print
    them (values a layout already rounded, e.g. percentages with 2, stay as they are; full precision stays in
    the JSON / CSV); None empty."""
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return str(value) if not np.isfinite(value) or round(value, 4) == value else f"{value:.4f}"
    return str(value)


def _frame(records, columns=None) -> pd.DataFrame:
    """An object DataFrame: None stays None (empty in CSV and markdown) instead of becoming NaN."""
    return pd.DataFrame(records, columns=columns, dtype=object)


def _markdown(df: pd.DataFrame) -> str:
    return df.apply(lambda col: col.map(_fmt)).to_markdown(index=False, disable_numparse=True)


def _prov(provenance: Mapping[str, Any], key: str) -> Any:
    if key == "preset":
        return provenance.get("preset", provenance.get("profile"))
    return provenance.get(key)


def detector_description(detector: Any) -> str:
    return ORACLE_WORDING if detector == "oracle" else _fmt(detector)


def _is_synthetic(provenance: Mapping[str, Any]) -> bool:
    return "synth" in _fmt(provenance.get("dataset")).lower()


def _split_row(row: Mapping[str, Any], per_class: Mapping[str, float] | None) -> tuple[dict, dict]:
    main = {k: v for k, v in row.items() if not k.startswith("AP/")}
    per_class = dict(per_class) if per_class else {k[3:]: v for k, v in row.items() if k.startswith("AP/")}
    return main, per_class


def _provenance_table(provenance: Mapping[str, Any]) -> pd.DataFrame:
    fields = list(PROVENANCE_FIELDS) + [k for k in provenance if k not in PROVENANCE_FIELDS and k != "profile"]
    values = [detector_description(_prov(provenance, f)) if f == "detector" else _prov(provenance, f) for f in fields]
    return _frame({"Field": ["preset/profile" if f == "preset" else f for f in fields], "Value": values})


def write_metrics(
    out_dir: str | Path,
    row: Mapping[str, Any],
    provenance: Mapping[str, Any],
    per_class: Mapping[str, float] | None = None,
    extra: list[str] | None = None,
) -> tuple[Path, Path]:
    """Write ``metrics.md`` (provenance, main metrics, per-class AP, then the ``extra`` markdown lines) and a
    one-row ``metrics.csv``."""
    out_dir = Path(out_dir)
    main, per_class = _split_row(row, per_class)
    lines = ["# Metrics", ""]
    if _prov(provenance, "detector") == "oracle":
        lines += [
            f"Detector: **{ORACLE_WORDING}**: the 2D stage is given the ground truth; these are 3D-only numbers.",
            "",
        ]
    if _is_synthetic(provenance):
        lines += ["Measured on the synthetic world: not comparable with the paper's nuScenes / AV2 numbers.", ""]
    lines += [
        "## Provenance",
        "",
        _markdown(_provenance_table(provenance)),
        "",
        "## Main metrics",
        "",
        _markdown(_frame([main])),
        "",
        "## Per-class AP",
        "",
        _markdown(_frame({"Class": list(per_class), "AP": list(per_class.values())})),
        "",
    ] + list(extra or [])
    flat = {**main, **{f"AP/{c}": v for c, v in per_class.items()}}
    flat.update({f: _prov(provenance, f) for f in PROVENANCE_FIELDS})
    flat.update({k: v for k, v in provenance.items() if k not in flat and k != "profile"})
    md = atomic_write_text(out_dir / "metrics.md", "\n".join(lines))
    csv = atomic_write_text(out_dir / "metrics.csv", _frame([flat]).to_csv(index=False))
    return md, csv


def print_metrics(row: Mapping[str, Any], per_class: Mapping[str, float] | None = None, console=None) -> None:
    """Print the main metrics and the per-class AP as rich tables."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    main, per_class = _split_row(row, per_class)
    for title, header, items in (("Metrics", "Metric", main), ("Per-class AP", "Class", per_class)):
        table = Table(title=title)
        table.add_column(header)
        table.add_column("Value", justify="right")
        for k, v in items.items():
            table.add_row(str(k), _fmt(v))
        console.print(table)


def _measured_source(provenance: Mapping[str, Any]) -> str:
    return (
        f"measured: {_fmt(_prov(provenance, 'dataset'))}, {_fmt(_prov(provenance, 'preset'))}, "
        f"{detector_description(_prov(provenance, 'detector'))}, commit {_fmt(_prov(provenance, 'commit'))}"
    )


def write_main_table_report(
    out_dir: str | Path, dataset: Literal["nuscenes", "av2"], row: Mapping[str, Any], provenance: Mapping[str, Any]
) -> tuple[Path, Path]:
    """Our row under the paper's Table I (nuScenes) or Table III (AV2): ``table1_main.md`` / ``table3_av2.md``
    and their CSV twins. The paper's rows carry source "paper (Table I)"; ours says what it was measured on."""
    if dataset not in ("nuscenes", "av2"):
        raise ValueError(f"dataset must be 'nuscenes' or 'av2', not {dataset!r}")
    table: PaperTable = TABLE_I if dataset == "nuscenes" else TABLE_III
    stem = "table1_main" if dataset == "nuscenes" else "table3_av2"
    columns = [c for c in table.columns if c != "FPS"] + ["FPS"]
    source = f"paper ({table.title})"

    def printed(v):  # the paper prints Tables I-III's metrics with 3 decimals (0.830, not 0.83)
        return f"{v:.3f}" if isinstance(v, float) else v

    records = [
        {"Source": source, **{c: printed(rec.get(c)) for c in columns}, "Ours (paper)": "yes" if rec["ours"] else ""}
        for rec in table.records()
    ]
    ours = {
        "Method": provenance.get("method", "StereoMV2D (this reproduction)"),
        "Img Size": provenance.get("img_size"),
        "Backbone": provenance.get("backbone"),
        "Frames": provenance.get("frames"),
        "FPS": _prov(provenance, "fps"),
    }
    ours.update({c: row.get(c) for c in columns if c not in ours})
    records.append({"Source": _measured_source(provenance), **{c: ours[c] for c in columns}, "Ours (paper)": ""})
    df = _frame(records, columns=["Source"] + columns + ["Ours (paper)"])

    data_name = f"{_fmt(_prov(provenance, 'dataset'))} {_fmt(_prov(provenance, 'split'))}".strip()
    lines = [
        f"# {table.title}: {table.split}, paper vs. measured",
        "",
        f'Rows with source "{source}" are the paper\'s published numbers on {table.split} '
        f"(their hardware; {'FPS on an RTX3090, fp32' if table is TABLE_I else 'the paper reports no FPS here'}), "
        'transcribed from the tex, not measured here. "Ours (paper)" marks the paper\'s own method (gray rows).',
        "",
        f"The last row is measured by this project on {data_name or 'an unnamed dataset'} "
        f"(preset {_fmt(_prov(provenance, 'preset'))}, detector {detector_description(_prov(provenance, 'detector'))}, "
        f"commit {_fmt(_prov(provenance, 'commit'))}, device {_fmt(_prov(provenance, 'device'))}, "
        f"date {_fmt(_prov(provenance, 'date'))}).",
        "",
    ]
    if _is_synthetic(provenance):
        lines += [
            "**The measured row comes from the synthetic world: its numbers are not comparable with the paper's.**",
            "",
        ]
    if _prov(provenance, "detector") == "oracle":
        lines += [f"**The measured row uses {ORACLE_WORDING}: a 3D-only upper bound, not the paper's pipeline.**", ""]
    lines += [f"Caption ({table.title}): {table.caption}", "", _markdown(df), ""]
    md = atomic_write_text(Path(out_dir) / f"{stem}.md", "\n".join(lines))
    csv = atomic_write_text(Path(out_dir) / f"{stem}.csv", df.to_csv(index=False))
    return md, csv
