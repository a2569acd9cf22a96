"""`smv2d config`: list, show and compare experiment presets."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich import box
from rich.table import Table

from smv2d.cli.common import SetOption, console, resolve_config
from smv2d.config import PRESET_SUMMARIES, PRESETS, dump, to_dict, to_toml

app = typer.Typer(
    help="List, show and compare experiment presets and config files.",
    no_args_is_help=True,
    rich_markup_mode=None,  # help text as written (rich markup would eat square brackets)
)


@app.command("list")
def list_presets() -> None:
    """List the named presets."""
    table = Table(title="smv2d presets", box=box.SIMPLE_HEAD)
    table.add_column("preset", style="bold", no_wrap=True)
    table.add_column("data", no_wrap=True)
    table.add_column("model", no_wrap=True)
    table.add_column("description")
    for name, cfg in PRESETS.items():
        w, h = cfg.data.image_size
        model = f"{cfg.model.backbone.replace('resnet', 'R')}-{cfg.model.decoder_frames}"
        table.add_row(name, f"{cfg.data.dataset} {w}x{h}", model, PRESET_SUMMARIES.get(name, ""))
    console.print(table)


@app.command("show")
def show(
    preset: str = typer.Argument(..., help="Preset name (see `smv2d config list`) or a .toml config file."),
    overrides: Optional[List[str]] = SetOption,
    comments: bool = typer.Option(True, "--comments/--no-comments", help="Precede each key with its description."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Also write the TOML to this file (atomically)."),
) -> None:
    """Print the resolved config as TOML."""
    cfg = resolve_config(preset, overrides)
    if out is not None:
        from smv2d.utils.io import check_writable

        check_writable(out.parent, "--out")  # before anything is printed
    text = to_toml(cfg, comments=comments)
    typer.echo(text, nl=False)
    if out is not None:
        dump(cfg, out, comments=comments)


@app.command("diff")
def diff(
    a: str = typer.Argument(..., help="First preset or .toml file."),
    b: str = typer.Argument(..., help="Second preset or .toml file."),
    overrides: Optional[List[str]] = typer.Option(None, "--set", "-s", help="Overrides applied to B."),
) -> None:
    """Show the fields on which two configs differ."""
    da, db = to_dict(resolve_config(a, None)), to_dict(resolve_config(b, overrides))
    table = Table(title=f"{a} -> {b}")
    table.add_column("field")
    table.add_column(a)
    table.add_column(b)
    rows = [("name", da["name"], db["name"])] if da["name"] != db["name"] else []
    for section in ("data", "model", "train", "eval"):
        for key, va in da[section].items():
            if db[section][key] != va:
                rows.append((f"{section}.{key}", va, db[section][key]))
    for row in rows:
        table.add_row(*map(str, row))
    console.print(table if rows else "the two configs are identical")
