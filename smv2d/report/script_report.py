"""The markdown + csv report of an analysis script under scripts/ (ours): a title, what the table is, where its
numbers come from (dataset, runs), the commit, date and command that wrote it, then the table."""

from __future__ import annotations

import shlex
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd


def load_diagnostics(run: Path, split: str) -> pd.DataFrame:
    """The per-RoI diagnostics that `smv2d eval` wrote for ``run`` (a work dir) on ``split``."""
    path = run / f"eval_{split}" / "diagnostics.csv"
    if not path.is_file():
        raise SystemExit(f"{path}: no such file (run `smv2d eval -c {run}/latest.pth` first)")
    return pd.read_csv(path)


def write_script_report(
    name: str,
    title: str,
    about: str,
    provenance: str,
    table: pd.DataFrame,
    script: str,
    argv: list[str],
    *,
    commit: str,
    report_dir: Path = Path("reports"),
) -> str:
    """Writes ``report_dir/name.md`` and ``.csv`` and returns the markdown. ``provenance`` names the dataset and the
    runs; the commit (the caller's ``git_commit()``), the UTC date and the command (``python scripts/<script>
    <argv>``) are appended to it."""
    command = f"python scripts/{script} " + " ".join(shlex.quote(a) for a in argv)
    lines = [
        f"# {title}",
        "",
        about,
        "",
        f"{provenance}. Commit {commit}, {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. Command: `{command}`",
        "",
        table.to_markdown(index=False),
        "",
    ]
    out = report_dir / name
    out.parent.mkdir(parents=True, exist_ok=True)
    text = "\n".join(lines)
    out.with_suffix(".md").write_text(text)
    table.to_csv(out.with_suffix(".csv"), index=False)
    return text
