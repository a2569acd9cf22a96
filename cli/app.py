"""The `smv2d` application: subcommands, `--version`, and errors as one red line on stderr."""

from __future__ import annotations

import errno
import os
import sys
from typing import Optional, Sequence

import typer

import smv2d
from smv2d.cli import config as config_cmd
from smv2d.cli import data as data_cmd
from smv2d.cli import engine
from smv2d.cli.common import err_console
from smv2d.errors import SMV2DError

app = typer.Typer(
    name="smv2d",
    help="Reproduce, ablate and measure StereoMV2D (multi-view 3D detection with sparse temporal stereo).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,  # help text as written: rich markup would eat "[data]" and "[eval]"
)
app.add_typer(data_cmd.app, name="data")
app.command("train")(engine.train)
app.command("eval")(engine.evaluate)
app.command("ablate")(engine.ablate)
app.command("ladder")(engine.ladder)
app.command("bench")(engine.bench)
app.command("viz")(engine.viz)
app.add_typer(config_cmd.app, name="config")


class _State:
    debug = False


def _version(value: bool) -> None:
    if value:
        typer.echo(f"smv2d {smv2d.__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
    debug: bool = typer.Option(False, "--debug", help="Show the full traceback of an error."),
) -> None:
    _State.debug = debug


def _die_with_parent() -> None:
    """A row's train / eval child of `smv2d ablate` (SMV2D_PARENT_PID set) ends when its parent dies, even by
    kill -9 (Linux: PR_SET_PDEATHSIG), instead of training on alone."""
    parent = os.environ.get("SMV2D_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != parent:  # the parent died before the call above
        sys.exit(1)


def _click_exceptions():
    """The click exceptions typer raises (typer >= 0.2x carries its own copy of click as typer._click)."""
    try:
        from typer._click import exceptions
    except ImportError:  # pragma: no cover - older typer uses click itself
        from click import exceptions
    return exceptions


def usage_message(e: Exception) -> str:
    """A command-line usage error as one line, with the help command to run (the same style as every other error)."""
    message = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    return f"{message} (see `{ctx.command_path} --help`)" if ctx is not None else message


def error_message(e: Exception) -> str:
    """Any other error as one line: ours as written, a file system's naming the path, the rest marked unexpected."""
    if isinstance(e, SMV2DError):
        return str(e)
    if isinstance(e, OSError) and e.errno in (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT):
        return f"cannot write {e.filename or 'a file'}: {e.strerror}"
    if isinstance(e, OSError) and e.errno in (errno.ENOTDIR, errno.EEXIST) and e.filename:
        return f"{e.filename}: {e.strerror} (a file is where a folder is needed: give another path or move the file)"
    if isinstance(e, OSError) and e.filename and e.strerror:  # e.g. a folder asked for where a file is
        return f"{e.filename}: {e.strerror}"
    return f"{type(e).__name__}: {e} (unexpected; rerun with --debug for the traceback)"


def _print_error(message: str) -> None:
    err_console.print(f"error: {message}", style="bold red", markup=False, highlight=False)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """Console-script entry point. Exit status: 0 ok, 1 error, 2 usage error; every error is one line on stderr."""
    _State.debug = False
    _die_with_parent()
    command = typer.main.get_command(app)
    click_errors = _click_exceptions()
    try:
        code = command.main(args=list(argv) if argv is not None else None, prog_name="smv2d", standalone_mode=False)
    except SystemExit:
        raise
    except click_errors.ClickException as e:
        if type(e).__name__ == "NoArgsIsHelpError":  # `smv2d data` alone: its help
            e.show()
        else:
            _print_error(usage_message(e))
        sys.exit(e.exit_code)
    except typer.Abort:
        _print_error("aborted")
        sys.exit(1)
    except Exception as e:  # noqa: BLE001 - every error becomes one line unless --debug
        if _State.debug:
            raise
        _print_error(error_message(e))
        sys.exit(getattr(e, "exit_code", 1))
    sys.exit(code if isinstance(code, int) and not isinstance(code, bool) else 0)


if __name__ == "__main__":
    main()
