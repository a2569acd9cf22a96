import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
    setuptools_cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setuptools_cfg["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "smv2d").rglob("__init__.py")}
    found |= {
        "smv2d.cli." + ".".join(p.parent.relative_to(ROOT / "cli").parts) if p.parent != ROOT / "cli" else "smv2d.cli"
        for p in (ROOT / "cli").rglob("__init__.py")
    }
    assert found == listed, (
        f"pyproject.toml [tool.setuptools] packages differ: missing {found - listed}, stale {listed - found}"
    )
    assert setuptools_cfg["package-dir"]["smv2d.cli"] == "cli"


def test_cli_is_installed_under_the_project_namespace():
    import smv2d.cli.app

    assert Path(smv2d.cli.app.__file__).resolve().parent == ROOT / "cli"
