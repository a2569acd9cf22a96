"""Test-time variants of one trained checkpoint (ours): the same weights evaluated with settings that keep the
weights (an oracle, an inference switch), side by side with the temporal-stereo diagnostics.

An oracle applied at evaluation only asks "what would this network do if that link were right", without
retraining; `smv2d ladder` answers the other question (trained with it). This module evaluates and flattens the
results into rows; ``smv2d.report.variants`` writes them. Used by ``scripts/velocity_oracle.py`` (and
``stereo_mono_ratios`` by ``scripts/seed_noise.py``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import pandas as pd

SUBSETS = {"history": "correct history", "static": "correct history, static", "moving": "correct history, moving"}
"""The diagnostics' depth-error subsets a row reports: RoIs with a correct history (their top-1 match is their own
previous RoI), all of them / static / moving objects."""


def stereo_mono_ratios(diagnostics: Mapping[str, Any], subsets: Mapping[str, str] = SUBSETS) -> dict[str, float]:
    """``stereo / mono <short>``: median stereo over median mono depth error of each subset (short -> subset name)."""
    table = {r["subset"]: r for r in diagnostics.get("depth_errors_m", [])}
    return {
        f"stereo / mono {short}": round(r["median stereo"] / r["median mono"], 3)
        for short, name in subsets.items()
        if (r := table.get(name)) and r.get("median mono")
    }


def variant_row(label: str, overrides: Sequence[str], result: Mapping[str, Any]) -> dict[str, Any]:
    """One flat row: the detection metrics, matching, and per subset the median depth errors and stereo / mono."""
    row, diag = result["row"], result["diagnostics"]
    out: dict[str, Any] = {
        "variant": label,
        "overrides": " ".join(overrides) or "-",
        "mAP": row.get("mAP"),
        "NDS": row.get("NDS"),
        "mATE": row.get("mATE"),
        "mAVE": row.get("mAVE"),
        "matching top-1": diag.get("matching_top1_accuracy"),
        "window hit": diag.get("window_hit_rate_correct_history"),
    }
    subsets = {r["subset"]: r for r in diag.get("depth_errors_m", [])}
    for short, name in SUBSETS.items():
        r = subsets.get(name)
        if r is None:
            continue
        out[f"RoIs {short}"] = r["RoIs"]
        for source in ("mono", "prior", "stereo", "fused", "final"):
            out[f"median {source} {short} (m)"] = r.get(f"median {source}")
        out.update(stereo_mono_ratios(diag, {short: name}))
    return out


def run_variants(
    checkpoint: str | Path, variants: Mapping[str, Sequence[str]], work_dir: Path, progress: bool = True
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Evaluate ``checkpoint`` once per variant (label -> ``section.field=value`` overrides, applied to the
    checkpoint's own config) into ``work_dir/<i>/``. -> (one row per variant, the first variant's provenance)."""
    from rich.progress import track

    from smv2d.engine.evaluate import evaluate

    rows, provenance = [], None
    for i, (label, overrides) in enumerate(track(list(variants.items()), description="variants", disable=not progress)):
        result = evaluate(checkpoint, out_dir=work_dir / f"{i:02d}", progress=False, overrides=list(overrides))
        rows.append(variant_row(label, overrides, result))
        provenance = provenance or result["provenance"]
    return pd.DataFrame(rows), provenance
