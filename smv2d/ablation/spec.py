"""Ablation specs: one TOML file per paper table under ``ablations/`` (a new ablation is a new file).

A spec names its paper table, a title, the metric columns, the base preset and its rows; a row has a
label, its ``set`` overrides (the same strings as ``--set``) and the paper's cells for that row::

    table = 5
    title = "Fusion of the monocular and stereo queries"
    base = "stereomv2d-s-r50"
    metrics = ["mAP", "NDS"]

    [[rows]]
    label = "avg-fusion"
    set = ["model.fusion=avg"]
    paper = { "Fusion Methods" = "avg-fusion", mAP = 38.2, NDS = 41.1 }

``base = true`` on a row marks the paper's default configuration (it may resolve to the base preset);
every other row must change the config, and no two rows may resolve to the same config. ``noise = true`` on one
row (ours) makes its seeds, not the base row's, measure the table's seed noise (e.g. a far cheaper row).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import tomllib

from smv2d.config import apply_overrides, get_preset
from smv2d.errors import ConfigError
from smv2d.report.paper import TABLES

METRICS = ("mAP", "NDS", "Memory", "FPS")
"""Metric columns a spec may ask for: mAP / NDS from the official evaluator, Memory = the allocator peak of one
training step (MiB, `smv2d bench`'s measurement, ``runner.measure_train_step_memory``), FPS = evaluation frames per
second."""

SPEC_KEYS = {"table", "title", "base", "metrics", "rows", "description", "claims", "warm_start", "margins"}
CLAIM_OPERATORS = (">=", "<=", ">", "<")
ROW_KEYS = {"label", "set", "paper", "base", "noise"}


def ablations_dir() -> Path:
    """The specs shipped with the project (``ablations/`` at the repository root)."""
    return Path(__file__).resolve().parents[2] / "ablations"


def available() -> list[str]:
    return sorted(p.stem for p in ablations_dir().glob("*.toml"))


@dataclass(frozen=True)
class SpecRow:
    label: str
    overrides: tuple[str, ...]
    """``section.field=value`` strings applied after the base preset and the profile."""
    paper: dict[str, Any] = field(default_factory=dict)
    """The paper's cells for this row (label columns and metrics), as printed in its table."""
    is_base: bool = False
    """The paper's default configuration (the gray / "ours" row)."""
    measures_noise: bool = False
    """Trained with the profile's noise seeds: its seeds' spread is the table's seed noise (the base row unless a
    row of the spec says ``noise = true``)."""


@dataclass(frozen=True)
class Claim:
    """One ordering the paper claims between two rows of its table, e.g. ``mAP: mixed > stereo``."""

    metric: str
    better: str
    op: str
    worse: str

    def __str__(self) -> str:
        return f"{self.metric}: {self.better} {self.op} {self.worse}"


def parse_claim(text: str, labels: list[str], metrics: tuple[str, ...]) -> Claim:
    """``"METRIC: ROW OP ROW"`` (OP one of >, >=, <, <=; rows by label) -> Claim; ConfigError naming what is wrong."""
    metric, sep, rest = text.partition(":")
    metric = metric.strip()
    if not sep or metric not in metrics:
        raise ConfigError(
            f'claim {text!r}: expected "METRIC: ROW OP ROW" with METRIC one of the spec\'s metrics {list(metrics)}'
        )
    for op in CLAIM_OPERATORS:
        if op in rest:
            a, b = (x.strip() for x in rest.split(op, 1))
            break
    else:
        raise ConfigError(f"claim {text!r}: no comparison; valid operators: {' '.join(CLAIM_OPERATORS)}")
    for label in (a, b):
        if label not in labels:
            raise ConfigError(f"claim {text!r}: no row labelled {label!r}; rows: {labels}")
    return Claim(metric, a, op, b)


@dataclass(frozen=True)
class AblationSpec:
    name: str
    path: Path
    table: int
    title: str
    base: str
    metrics: tuple[str, ...]
    rows: tuple[SpecRow, ...]
    description: str = ""
    claims: tuple[Claim, ...] = ()
    """The orderings the paper claims (``claims = ["mAP: mixed > stereo", ...]``): each report ends with a
    verdict per claim."""
    warm_start: bool = True
    """Whether the rows start from the profile's shared, frozen image stage (where the profile has one, see
    ``Profile.warm_start``); ``warm_start = false`` for a table whose rows change the image stage itself (its
    detector or input size): they train it."""
    margins: tuple[tuple[str, float], ...] = ()
    """``margins = { mAP = 0.5 }``: the equivalence margin of a metric's claims in the table's units (a paired
    difference within +-margin by TOST is the verdict "equivalent"); unnamed metrics take
    ``smv2d.ablation.verdicts.MARGINS`` (mAP, NDS: 0.5 points), others have no equivalence verdict."""

    def margin(self, metric: str) -> float | None:
        from smv2d.ablation.verdicts import MARGINS

        return dict(self.margins).get(metric, MARGINS.get(metric))

    @property
    def claimed_rows(self) -> set[str]:
        """The labels of the rows a claim compares: each is trained with the profile's noise seeds (paired)."""
        return {label for c in self.claims for label in (c.better, c.worse)}

    @property
    def paper_table(self):
        return TABLES[self.table]

    @property
    def label_columns(self) -> tuple[str, ...]:
        """The paper table's columns that describe a row (everything that is not a metric)."""
        return tuple(c for c in self.paper_table.columns if c not in METRICS)


def _fail(path: Path, where: str, message: str) -> None:
    raise ConfigError(f"{path}: {where}: {message}")


def _required_and_base(path: Path, raw: dict[str, Any], required: tuple[str, ...]):
    """Check a spec's required keys and its metrics (tables and probes alike); return its base preset's config."""
    for key in required:
        if key not in raw:
            _fail(path, "top level", f"missing key {key!r}")
    if not isinstance(raw.get("warm_start", True), bool):
        _fail(
            path,
            "warm_start",
            f"{raw['warm_start']!r}: expected true (the rows start from the profile's shared "
            "image stage) or false (each row trains its own)",
        )
    bad = [m for m in raw["metrics"] if m not in METRICS]
    if bad or not raw["metrics"]:
        _fail(path, "metrics", f"{bad or 'empty'}: valid metrics are {list(METRICS)}")
    try:
        return get_preset(raw["base"])
    except ConfigError as e:
        _fail(path, "base", str(e))


def load_spec(name_or_path: str | Path) -> "AblationSpec | ProbeSpec":
    """A spec by name (``ablations/<name>.toml``) or by path; every field is checked, errors name the file and row."""
    text = str(name_or_path)
    path = Path(text) if text.endswith(".toml") else ablations_dir() / f"{text}.toml"
    if not path.is_file():
        valid = ", ".join(available()) or "(none found)"
        raise ConfigError(
            f"unknown ablation {text!r} (no file {path}); valid ablations: {valid}, all, probes, or a .toml spec path"
        )
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: not a text file (byte {e.start} is not UTF-8); an ablation spec is a TOML file like "
            "ablations/query.toml"
        ) from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the ablation spec: {e.strerror}") from None
    if "probe" in raw:
        return _load_probe(path, raw)
    unknown = set(raw) - SPEC_KEYS
    if unknown:
        _fail(path, "top level", f"unknown key(s) {sorted(unknown)}; valid keys: {sorted(SPEC_KEYS)}")
    base_cfg = _required_and_base(path, raw, ("table", "title", "base", "metrics", "rows"))
    if raw["table"] not in TABLES:
        _fail(path, "table", f"{raw['table']!r} is not a table of the paper; valid: {sorted(TABLES)}")
    paper_columns = set(TABLES[raw["table"]].columns)
    rows: list[SpecRow] = []
    resolved: dict[Any, str] = {}
    for i, r in enumerate(raw["rows"], 1):
        where = f"row {i} ({r.get('label', '?')!r})"
        unknown = set(r) - ROW_KEYS
        if unknown:
            _fail(path, where, f"unknown key(s) {sorted(unknown)}; valid keys: {sorted(ROW_KEYS)}")
        if "label" not in r or "set" not in r:
            _fail(path, where, "a row needs a label and a set list (the overrides)")
        if not isinstance(r["set"], list) or not all(isinstance(o, str) for o in r["set"]):
            _fail(
                path,
                where,
                f'set = {r["set"]!r}: expected a list of "section.field=value" strings, '
                'e.g. set = ["model.fusion=avg"] (or [] for the base row)',
            )
        paper = dict(r.get("paper", {}))
        if set(paper) - paper_columns:
            _fail(
                path,
                where,
                f"paper cell(s) {sorted(set(paper) - paper_columns)} are not columns of "
                f"Table {TABLES[raw['table']].roman}: {list(TABLES[raw['table']].columns)}",
            )
        try:
            cfg = apply_overrides(base_cfg, r["set"])
        except ConfigError as e:
            _fail(path, where, str(e))
        if not isinstance(r.get("noise", False), bool) or not isinstance(r.get("base", False), bool):
            _fail(path, where, "base / noise must be true or false")
        row = SpecRow(r["label"], tuple(r["set"]), paper, bool(r.get("base", False)), bool(r.get("noise", False)))
        if cfg == base_cfg and not row.is_base:
            _fail(
                path,
                where,
                f"{list(row.overrides)} changes nothing from the base preset {raw['base']!r} "
                "(mark the paper's default row with base = true)",
            )
        if cfg in resolved:
            _fail(path, where, f"resolves to the same config as row {resolved[cfg]!r}")
        resolved[cfg] = row.label
        rows.append(row)
    if not rows:
        _fail(path, "rows", "a spec needs at least one row")
    flagged = [r.label for r in rows if r.measures_noise]
    if len(flagged) > 1:
        _fail(path, "rows", f"noise = true on {flagged}: at most one row measures the seed noise")
    if not flagged:  # the paper's default row measures it
        rows = [replace(r, measures_noise=r.is_base) for r in rows]
    claims = raw.get("claims", [])
    if not isinstance(claims, list) or not all(isinstance(c, str) for c in claims):
        _fail(path, "claims", f'{claims!r}: expected a list of "METRIC: ROW OP ROW" strings')
    try:
        parsed = tuple(parse_claim(c, [r.label for r in rows], tuple(raw["metrics"])) for c in claims)
    except ConfigError as e:
        _fail(path, "claims", str(e))
    margins = raw.get("margins", {})
    if not isinstance(margins, dict) or not all(
        k in raw["metrics"] and isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
        for k, v in margins.items()
    ):
        _fail(path, "margins", f"{margins!r}: expected {{ METRIC = positive number }} for metrics of {raw['metrics']}")
    return AblationSpec(
        path.stem,
        path,
        raw["table"],
        raw["title"],
        raw["base"],
        tuple(raw["metrics"]),
        tuple(rows),
        raw.get("description", ""),
        parsed,
        raw.get("warm_start", True),
        tuple((k, float(v)) for k, v in margins.items()),
    )


PROBE_KEYS = {"probe", "title", "base", "metrics", "knob", "values", "arms", "gains", "description", "warm_start"}


@dataclass(frozen=True)
class ProbeSpec:
    """Ours, beyond the paper: a probe sweeps one knob (typically of the synthetic world, ``data.world_*``) over
    ``values`` and trains every ``arm`` (e.g. mixed and mono queries) at each value, to show how a ``gain``
    (arm minus arm, e.g. the stereo gain mixed - mono) depends on the knob. Its rows are value x arm; the base
    row (the knob at the base preset's value, first arm) also runs the profile's noise seeds."""

    name: str
    path: Path
    title: str
    base: str
    metrics: tuple[str, ...]
    knob: str
    values: tuple[Any, ...]
    arms: tuple[SpecRow, ...]
    gains: tuple[tuple[str, str], ...]
    rows: tuple[SpecRow, ...]
    description: str = ""
    table = None
    claims: tuple[Claim, ...] = ()
    warm_start: bool = True


def _load_probe(path: Path, raw: dict[str, Any]) -> ProbeSpec:
    unknown = set(raw) - PROBE_KEYS
    if unknown:
        _fail(path, "top level", f"unknown key(s) {sorted(unknown)}; valid keys of a probe: {sorted(PROBE_KEYS)}")
    base_cfg = _required_and_base(path, raw, ("title", "base", "metrics", "knob", "values", "arms", "gains"))
    knob, values = raw["knob"], raw["values"]
    if not isinstance(values, list) or len(values) < 2:
        _fail(path, "values", f"{values!r}: a probe needs a list of at least two values of {knob}")
    section, _, field_name = knob.partition(".")
    try:
        default = getattr(getattr(base_cfg, section), field_name)
        for v in values:
            apply_overrides(base_cfg, [f"{knob}={v}"])
    except (ConfigError, AttributeError) as e:
        _fail(path, "knob", f"{knob} = {values}: {e}")
    if default not in values:
        _fail(
            path,
            "values",
            f"{values} must include the base preset's {knob} = {default} (its row measures the seed noise)",
        )
    arms = []
    for i, a in enumerate(raw["arms"], 1):
        if set(a) - {"label", "set"} or "label" not in a or not isinstance(a.get("set"), list):
            _fail(path, f"arm {i}", 'an arm is { label = "...", set = ["section.field=value", ...] } (set may be [])')
        arms.append(SpecRow(a["label"], tuple(a["set"])))
    labels = [a.label for a in arms]
    gains = []
    for g in raw["gains"]:
        a, sep, b = str(g).partition(" - ")
        if not sep or a.strip() not in labels or b.strip() not in labels:
            _fail(path, "gains", f'{g!r}: expected "ARM - ARM" with arms {labels}')
        gains.append((a.strip(), b.strip()))
    rows = []
    seen: dict[Any, str] = {}
    for v in values:
        for i, arm in enumerate(arms):
            label = f"{field_name}={v} / {arm.label}"
            overrides = (f"{knob}={v}", *arm.overrides)
            try:
                cfg = apply_overrides(base_cfg, overrides)
            except ConfigError as e:
                _fail(path, f"arm {arm.label!r} at {knob} = {v}", str(e))
            if cfg in seen:
                _fail(path, f"arm {arm.label!r} at {knob} = {v}", f"resolves to the same config as {seen[cfg]!r}")
            seen[cfg] = label
            rows.append(SpecRow(label, overrides, {}, v == default and i == 0, v == default and i == 0))
    return ProbeSpec(
        path.stem,
        path,
        raw["title"],
        raw["base"],
        tuple(raw["metrics"]),
        knob,
        tuple(values),
        tuple(arms),
        tuple(gains),
        tuple(rows),
        raw.get("description", ""),
        warm_start=raw.get("warm_start", True),
    )


def load_specs(name: str) -> list[AblationSpec | ProbeSpec]:
    """``all`` = the paper's tables (every table spec under ``ablations/``, in table order); ``probes`` = every
    probe (ours); otherwise the one named."""
    if name in ("all", "probes"):
        loaded = [load_spec(n) for n in available()]
        if name == "all":
            return sorted((s for s in loaded if isinstance(s, AblationSpec)), key=lambda s: s.table)
        return [s for s in loaded if isinstance(s, ProbeSpec)]
    return [load_spec(name)]
