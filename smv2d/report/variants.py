"""The report of a checkpoint's test-time variants (ours): the rows ``smv2d.ablation.variants`` evaluated (one per
variant: the same weights with an oracle or an inference switch), as ``reports/<name>.md`` / ``.csv``. Used by
``scripts/velocity_oracle.py``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import pandas as pd

from smv2d.report.metrics import _markdown
from smv2d.utils.io import atomic_write_text


def write_variants_report(
    frame: pd.DataFrame,
    provenance: Mapping[str, Any],
    path_md: Path,
    title: str,
    intro: Sequence[str],
    command: str,
    figure: str | None = None,
) -> Path:
    """``path_md`` (+ the same name .csv): the intro, the provenance, the headline table and the full table."""
    path_md.parent.mkdir(parents=True, exist_ok=True)
    frame.to_csv(path_md.with_suffix(".csv"), index=False)
    keys = (
        "dataset",
        "split",
        "preset",
        "detector",
        "checkpoint",
        "iteration",
        "trained_at_commit",
        "commit",
        "device",
        "date",
        "samples",
    )
    prov = pd.DataFrame({"field": [*keys, "command"], "value": [provenance.get(k, "") for k in keys] + [command]})
    headline = [
        c
        for c in frame.columns
        if c in ("variant", "mAP", "NDS", "mATE", "mAVE")
        or c.startswith("stereo / mono")
        or c
        in (
            "median mono history (m)",
            "median stereo history (m)",
            "median fused history (m)",
            "median final history (m)",
        )
    ]
    lines = [
        f"# {title}",
        "",
        *intro,
        "",
        "## Provenance",
        "",
        _markdown(prov),
        "",
        "## Headline",
        "",
        _markdown(frame[headline]),
        "",
    ]
    if figure:
        lines += [f"![{title}]({figure})", ""]
    lines += [
        "## All columns",
        "",
        _markdown(frame),
        "",
        "Depth errors: medians of |camera depth - GT| (m) over RoIs with a correct history (their top-1 match "
        "is their own previous RoI), as in `smv2d eval`'s diagnostics; mAP / NDS / mATE / mAVE from the "
        "nuScenes devkit on the split above.",
        "",
    ]
    atomic_write_text(path_md, "\n".join(lines))
    return path_md
