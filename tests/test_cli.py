import os
import subprocess
import sys
from pathlib import Path

import pytest

import smv2d
from smv2d.cli.app import main
from smv2d.config import PRESETS, load
from smv2d.errors import ConfigError


def run(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    return e.value.code or 0, out, err


def test_help_lists_every_command(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0
    for command in ("data", "train", "eval", "ablate", "bench", "viz", "config"):
        assert command in out


def test_version(capsys):
    code, out, _ = run(["--version"], capsys)
    assert code == 0 and out.strip() == f"smv2d {smv2d.__version__}"


def test_config_show_with_override(capsys):
    code, out, _ = run(["config", "show", "stereomv2d-s-r50", "--set", "model.fusion=avg"], capsys)
    assert code == 0
    assert 'fusion = "avg"' in out.splitlines()
    assert "image_size = [1408, 512]" in out.splitlines()


def test_config_show_unknown_key_is_one_red_line_naming_valid_keys(capsys):
    code, out, err = run(["config", "show", "stereomv2d-s-r50", "--set", "model.nope=1"], capsys)
    assert code == 1 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: unknown key model.nope; valid keys of [model]:")
    assert "fusion" in lines[0] and "Traceback" not in err


def test_debug_shows_the_exception(capsys):
    with pytest.raises(ConfigError):
        main(["--debug", "config", "show", "stereomv2d-s-r50", "--set", "model.nope=1"])


def test_unknown_preset_lists_presets(capsys):
    code, _, err = run(["config", "show", "nope"], capsys)
    assert code == 1 and "synth-cpu" in err and "stereomv2d-t-r50" in err


def test_config_list(capsys):
    code, out, _ = run(["config", "list"], capsys)
    assert code == 0
    for name in PRESETS:
        assert name in out


def test_config_show_out_writes_loadable_file(tmp_path, capsys):
    path = tmp_path / "cfg.toml"
    code, out, _ = run(["config", "show", "synth-cpu", "-s", "model.query=mono", "--out", str(path)], capsys)
    assert code == 0 and path.read_text() == out
    assert load(path).model.query == "mono"


def test_config_show_reads_a_toml_file(tmp_path, capsys):
    path = tmp_path / "mine.toml"
    path.write_text('name = "mine"\n[model]\nfusion = "attn"\n')
    code, out, _ = run(["config", "show", str(path), "--no-comments"], capsys)
    assert code == 0 and 'fusion = "attn"' in out and 'name = "mine"' in out and "# " not in out.split("\n", 1)[1]


def test_config_diff(capsys):
    code, out, _ = run(["config", "diff", "stereomv2d-s-r50", "stereomv2d-t-r50"], capsys)
    assert code == 0 and "model.decoder_frames" in out and "data.image_size" in out and "model.fusion" not in out


def test_usage_error_exits_2(capsys):
    code, _, err = run(["config", "show"], capsys)
    assert code == 2 and "Missing argument" in err


def test_console_script_is_installed():
    exe = Path(sys.executable).parent / "smv2d"
    assert exe.exists(), f"console script not found beside {sys.executable}; install with pip install -e ."
    proc = subprocess.run(
        [str(exe), "config", "show", "stereomv2d-s-r50", "--set", "model.nope=1"],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "80"},
    )
    assert proc.returncode == 1
    assert len(proc.stderr.strip().splitlines()) == 1 and "valid keys of [model]" in proc.stderr
