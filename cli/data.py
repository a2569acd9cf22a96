"""`smv2d data`: generate the synthetic world and inspect datasets."""

from __future__ import annotations

import typer

from smv2d.cli.common import not_built

app = typer.Typer(help="Generate the synthetic world (nuScenes / AV2 format) and inspect datasets.",
                  no_args_is_help=True)


@app.command("synth")
def synth() -> None:
    """Write a procedurally generated dataset in the nuScenes or AV2 on-disk format."""
    not_built("data synth", 3, "the synthetic world generator")
