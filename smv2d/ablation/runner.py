"""`smv2d ablate`: resolve every row of a spec (profile preset + profile + user overrides + row), train and
evaluate each through `smv2d train` / `smv2d eval` in its own process, cache finished rows by the hash of
their resolved config, and collect the results for the report.

A row's work dir is ``<work-dir>/<hash>/`` (shared across tables: the paper's default row of Tables IV-VII is
one run). A row is finished when ``<hash>/eval/metrics.csv`` exists; an interrupted row resumes from its
``latest.pth``. The runner executes exactly the command lines ``--print-commands`` prints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import math
import os
import queue
import shlex
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import pandas as pd

from smv2d.ablation.profiles import WARM_START_CACHE_MB, Profile, scale_image_size
from smv2d.ablation.spec import AblationSpec, SpecRow
from smv2d.config import ExperimentConfig, apply_overrides, get_preset, to_dict, to_toml
from smv2d.config.io import _toml_value
from smv2d.config.schema import BOOKKEEPING
from smv2d.errors import SMV2DError
from smv2d.utils.io import atomic_write_text
from smv2d.utils.signals import sigterm_as_interrupt

KNOWN_TRAIN_SAMPLES = {("nuscenes", "v1.0-trainval", "train"): 28130, ("nuscenes", "v1.0-mini", "mini_train"): 323}
"""Keyframes of the official training splits (nuScenes devkit), to count the iterations of epoch-based rows."""


class AblationError(SMV2DError):
    """A row of an ablation failed; the message names the row and its log."""


class Interrupted(SMV2DError):
    """Ctrl-C (SIGINT) during `smv2d ablate` / `smv2d ladder`; the message says how to resume."""

    exit_code = 130


_CHILDREN: set[subprocess.Popen] = set()
"""The train / eval processes of the rows running now (terminated on an interrupt)."""
_STOPPING = threading.Event()
"""Set on Ctrl-C: a row's worker starts no further child, and a child it started just then stops itself."""


@dataclass(frozen=True)
class PlannedRow:
    spec: str
    row: SpecRow
    seed: int
    cfg: ExperimentConfig
    preset: str
    """The preset its command starts from (the profile's, or the spec's base)."""
    overrides: tuple[str, ...]
    """The resolved config as ``--set`` strings relative to ``preset`` (a self-contained command line)."""
    key: str
    work_dir: Path
    row_diff: tuple[str, ...] = ()
    """What this row changes from the profile's starting config (the ablation itself)."""
    is_noise: bool = False
    """An extra seed of the row that measures the noise (the default row unless the spec names another)."""
    needs: "PlannedRow | None" = None
    """The profile's warm start this row loads its frozen image stage from (run first); None: none."""
    stored_features: bool = False
    """Ours (speed): its evaluation reads the warm start's stored features (``smv2d eval --stored-features``): a row
    on the warm start whose tables have no FPS column."""

    def train_command(self, device: str = "auto") -> list[str]:
        return [
            "smv2d",
            "train",
            self.preset,
            *sum((["--set", o] for o in self.overrides), []),
            "--work-dir",
            str(self.work_dir),
            "--resume",
            "--device",
            device,
        ]

    def eval_command(self, device: str = "cpu") -> list[str]:
        return [
            "smv2d",
            "eval",
            "--checkpoint",
            str(self.work_dir / "latest.pth"),
            "--out",
            str(self.work_dir / "eval"),
            "--device",
            device,
            *(["--stored-features"] if self.stored_features else []),
        ]

    def shell(self, train_device: str = "auto") -> str:
        """The row's train && eval command line; the eval's device follows ``eval_device`` (as the runner's)."""
        return f"{shlex.join(self.train_command(train_device))} && {shlex.join(self.eval_command(eval_device(train_device)))}"


def config_key(cfg: ExperimentConfig) -> str:
    """Hash of what changes what is trained and measured: the fields that differ from the defaults (so that a
    field added to smv2d later, at its default, keeps existing keys), without the name and the bookkeeping, and
    for the synthetic datasets the world they open (a changed default world, e.g. a larger validation split,
    gives other keys: cached rows of the earlier world are not reused)."""
    default, d = to_dict(ExperimentConfig()), to_dict(cfg)
    changed = {
        f"{section}.{k}": v
        for section in ("data", "model", "train", "eval")
        for k, v in d[section].items()
        if (section, k) not in BOOKKEEPING and default[section][k] != v
    }
    from smv2d.data.factory import SYNTHETIC, world_config
    from smv2d.data.synth.world import GENERATOR_VERSION, world_identity

    if cfg.data.dataset in SYNTHETIC:  # the world itself (generator and every knob, the split included), not its name
        changed["world"] = {"generator_version": GENERATOR_VERSION, **world_identity(world_config(cfg.data))}
    return hashlib.sha256(json.dumps(changed, sort_keys=True).encode()).hexdigest()[:12]


def config_diff(base: ExperimentConfig, cfg: ExperimentConfig) -> list[str]:
    """``section.field=value`` strings that turn ``base`` into ``cfg`` (parsed back by ``apply_overrides``)."""
    a, b = to_dict(base), to_dict(cfg)
    out = [f"name={b['name']}"] if a["name"] != b["name"] else []
    for section in ("data", "model", "train", "eval"):
        for k, v in b[section].items():
            if a[section][k] != v:
                if isinstance(v, str):
                    value = v
                elif isinstance(v, list) and len(v) == 2 and k == "image_size":
                    value = f"{v[0]}x{v[1]}"
                else:
                    value = _toml_value(v)
                out.append(f"{section}.{k}={value}")
    return out


def _scaled(overrides: Iterable[str], scale: float) -> list[str]:
    out = []
    for o in overrides:
        key, _, value = o.partition("=")
        out.append(f"{key}={scale_image_size(value, scale)}" if key.strip() == "data.image_size" and scale != 1 else o)
    return out


WARM_START = "warm start"
"""The ``spec`` name of the profile's shared image-stage run (ours, ``Profile.warm_start``)."""


def warm_start_row(profile: Profile, preset: str, start: ExperimentConfig, work_root: Path) -> PlannedRow:
    """The profile's shared run whose backbone + FPN (and 2D detector) the rows load frozen: ``start`` (the
    config it is trained from) with ``profile.warm_start``."""
    cfg = apply_overrides(start, list(profile.warm_start or ()))
    key = config_key(cfg)
    cfg = dataclasses.replace(cfg, name=f"ablate-{profile.name}-{key}")
    row = SpecRow("shared image stage", tuple(profile.warm_start or ()))
    overrides = tuple(config_diff(get_preset(preset), cfg))
    return PlannedRow(
        WARM_START,
        row,
        cfg.train.seed,
        cfg,
        preset,
        overrides,
        key,
        work_root / key,
        tuple(o for o in overrides if not o.startswith("name=")),
    )


def warm_starts_of(rows: Iterable[PlannedRow]) -> list[PlannedRow]:
    """The distinct warm starts the rows load, in the rows' order (one per 2D detector)."""
    return list({r.needs.key: r.needs for r in rows if r.needs is not None}.values())


def loads_warm_start(start: ExperimentConfig, warm: PlannedRow) -> ExperimentConfig:
    """``start`` loading ``warm``'s image stage frozen (its features stored in the warm start's ``features/``), and
    its learned 2D detector frozen with it (its boxes cached)."""
    return apply_overrides(
        start,
        [
            f"model.pretrained={warm.work_dir / 'latest.pth'}",
            "model.freeze_image_stage=true",
            f"model.feature_cache_mb={WARM_START_CACHE_MB}",
            f"model.feature_cache_dir={warm.work_dir / 'features'}",
            f"model.freeze_detector2d={'true' if warm.cfg.model.detector != 'oracle' else 'false'}",
        ],
    )


def plan(
    specs: list[AblationSpec], profile: Profile, overrides: list[str], work_root: Path
) -> dict[str, list[PlannedRow]]:
    """Every spec's rows resolved (plus their seeds), by spec name. Where the profile has a warm start and the
    spec uses it, every row loads the warm start of its 2D detector, frozen (``PlannedRow.needs``)."""
    out: dict[str, list[PlannedRow]] = {}
    warm_starts: dict[tuple[str, str], PlannedRow] = {}

    def warm_for(preset: str, start: ExperimentConfig, detector: str) -> PlannedRow:
        warm_preset = profile.warm_start_preset or preset
        if (warm_preset, detector) not in warm_starts:
            base = (
                apply_overrides(get_preset(warm_preset), [*profile.overrides, *overrides])
                if profile.warm_start_preset
                else start
            )
            base = apply_overrides(base, [f"model.detector={detector}"])
            warm_starts[warm_preset, detector] = warm_start_row(profile, warm_preset, base, work_root)
        return warm_starts[warm_preset, detector]

    for spec in specs:
        preset = profile.preset or spec.base
        start = apply_overrides(get_preset(preset), [*profile.overrides, *overrides])
        uses_warm = profile.warm_start is not None and spec.warm_start
        if not uses_warm and start.model.freeze_image_stage:  # a spec without the warm start trains its own
            start = apply_overrides(
                start,
                [
                    "model.pretrained=",
                    "model.freeze_image_stage=false",
                    "model.freeze_detector2d=false",
                    "model.feature_cache_mb=0",
                ],
            )
        rows = []
        for row in spec.rows:
            row_overrides = _scaled(row.overrides, profile.image_scale)
            warm, row_start = None, start
            if uses_warm:
                warm = warm_for(preset, start, apply_overrides(start, row_overrides).model.detector)
                row_start = loads_warm_start(start, warm)
            cfg = apply_overrides(row_start, row_overrides)
            # the noise row and every row a claim compares run the profile's seeds (paired by seed across rows)
            seeded_row = row.measures_noise or row.label in getattr(spec, "claimed_rows", ())
            seeds = [cfg.train.seed] + ([s for s in profile.noise_seeds if s != cfg.train.seed] if seeded_row else [])
            for n, seed in enumerate(seeds):
                seeded = apply_overrides(cfg, [f"train.seed={seed}"])
                key = config_key(seeded)
                seeded = dataclasses.replace(seeded, name=f"ablate-{profile.name}-{key}")
                row_diff = tuple(o for o in config_diff(row_start, seeded) if not o.startswith("name="))
                rows.append(
                    PlannedRow(
                        spec.name,
                        row,
                        seed,
                        seeded,
                        preset,
                        tuple(config_diff(get_preset(preset), seeded)),
                        key,
                        work_root / key,
                        row_diff,
                        is_noise=n > 0,
                        needs=warm,
                        stored_features=warm is not None and "FPS" not in spec.metrics,
                    )
                )
        out[spec.name] = rows
    return out


def all_runs(plans: dict[str, list[PlannedRow]]) -> dict[str, PlannedRow]:
    """Every distinct run by key, the warm starts first (rows shared between specs once)."""
    unique: dict[str, PlannedRow] = {}
    for rows in plans.values():
        for r in rows:
            if r.needs is not None:
                unique.setdefault(r.needs.key, r.needs)
    for rows in plans.values():
        for r in rows:
            found = unique.setdefault(r.key, r)
            if found.stored_features and not r.stored_features:  # a table that reports its FPS runs it too
                unique[r.key] = dataclasses.replace(found, stored_features=False)
    return unique


def iterations(cfg: ExperimentConfig) -> str:
    """The row's training length as the trainer will count it (without opening the dataset)."""
    t = cfg.train
    if t.max_iters:
        return str(t.max_iters)
    n = KNOWN_TRAIN_SAMPLES.get((cfg.data.dataset, cfg.data.version, cfg.data.train_split))
    if n is None:
        return f"{t.epochs} epochs x (training samples / {t.batch_size} per GPU / GPUs)"
    return f"{t.epochs} epochs x {n} samples / {t.batch_size} = {t.epochs * -(-n // t.batch_size)} on one GPU (/ GPUs under torchrun)"


def dry_run_lines(plans: dict[str, list[PlannedRow]], profile: Profile) -> list[str]:
    lines, warm_listed = [], set()
    for spec, rows in plans.items():
        shared = [o for o in rows[0].overrides if o not in rows[0].row_diff and not o.startswith("name=")]
        lines.append(
            f"# {spec}: {len(rows)} runs, profile {profile.name} = {rows[0].preset} + "
            + (" ".join(shared) or "(no change)")
        )
        for warm in warm_starts_of(rows):
            first = warm.key not in warm_listed
            warm_listed.add(warm.key)
            lines.append(
                f"- {WARM_START} (ours: the rows' frozen image stage, detector {warm.cfg.model.detector})"
                f"{'' if first else ', listed above'}  [{warm.key}]  iterations: {iterations(warm.cfg)}"
            )
            lines.append(f"    {warm.preset} + " + (" ".join(warm.row_diff) or "(itself)"))
        for r in rows:
            noise = f", seed {r.seed} (noise)" if r.is_noise else ""
            lines.append(f"- {r.row.label}{noise}  [{r.key}]  iterations: {iterations(r.cfg)}")
            lines.append("    row: " + (" ".join(r.row_diff) or "(the profile's config itself)"))
    return lines


def is_finished(row: PlannedRow) -> bool:
    return (row.work_dir / "eval" / "metrics.csv").is_file()


FPS_ALONE = "fps_alone.json"
"""A row's FPS measured alone (``time_fps_alone``), beside its work dir's eval."""
TRAIN_STEP_MEMORY = "train_step_memory.json"
"""A row's training-step allocator peak (``measure_train_step_memory``), beside its work dir's eval."""


def read_result(row: PlannedRow) -> dict[str, Any] | None:
    """The measured values of a finished row: the eval's metrics row, peak training memory and timing."""
    if not is_finished(row):
        return None
    measured = pd.read_csv(row.work_dir / "eval" / "metrics.csv").iloc[0].to_dict()
    log = row.work_dir / "metrics.jsonl"
    if log.is_file():
        records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        peaks = [r["memory_mb"] for r in records if r.get("memory_mb") is not None]
        measured["Memory"] = max(peaks) if peaks else float("nan")
    step = row.work_dir / TRAIN_STEP_MEMORY
    if step.is_file():  # the Memory column is the allocator's peak; the process's (RSS on a CPU) is kept beside it
        measured["Memory_process"] = measured.get("Memory", float("nan"))
        measured["Memory"] = float(json.loads(step.read_text())["train_step_mb"])
    timing = row.work_dir / "ablate_row.json"
    if timing.is_file():
        measured.update(json.loads(timing.read_text()))
    alone = row.work_dir / FPS_ALONE
    if alone.is_file():  # the FPS column is the measurement alone; the eval's (other rows running) is kept beside it
        measured["FPS_concurrent"] = measured.get("FPS", float("nan"))
        measured["FPS"] = float(json.loads(alone.read_text())["fps"])
    return measured


def eval_device(device: str) -> str:
    """A row's evaluation runs on the GPU only when one was asked for by name; ``auto`` evaluates on the CPU."""
    return "cuda" if device == "cuda" else "cpu"


def time_fps_alone(
    rows: Iterable[PlannedRow],
    frames: int,
    device: str = "auto",
    notify: Callable[[str, PlannedRow, str], None] | None = None,
) -> None:
    """Ours (measurement): once every row has run, the FPS of each finished row given here (those of tables with an
    FPS column) measured again with nothing else running, over ``frames`` validation frames (``time_frames``),
    into ``<row>/fps_alone.json``: with ``--jobs N`` a row's own evaluation shares the machine with N - 1 other rows.
    A row already timed is not timed again; ``frames`` 0: nothing measured."""
    from smv2d.engine.evaluate import time_frames

    if frames <= 0:
        return
    _measure_finished_rows(
        rows,
        FPS_ALONE,
        "FPS alone",
        lambda ckpt: time_frames(ckpt, frames, device=eval_device(device)),
        lambda res: f"{res['fps']:.2f} FPS alone ({res['frames']} frames, {res['threads']} threads)",
        notify,
    )


def _measure_finished_rows(rows, filename: str, what: str, measure, describe, notify) -> None:
    """``measure(<row>/latest.pth)`` for each finished row not yet measured, written to ``<row>/<filename>``."""
    notify = notify or (lambda *a: None)
    for r in {r.key: r for r in rows}.values():
        path = r.work_dir / filename
        if not is_finished(r) or path.is_file() or _STOPPING.is_set():
            continue
        notify("start", r, what)
        result = measure(r.work_dir / "latest.pth")
        atomic_write_text(path, json.dumps(result))
        notify("timed", r, describe(result))


def measure_train_step_memory(
    rows: Iterable[PlannedRow],
    device: str = "auto",
    notify: Callable[[str, PlannedRow, str], None] | None = None,
) -> None:
    """Ours (measurement): once every row has run, the allocator peak of one training step of each finished row
    given here (those of tables with a Memory column), as `smv2d bench` measures it
    (``checkpoint_train_step_memory``: fixed frames and proposals), into ``<row>/train_step_memory.json``; a row
    already measured is not measured again."""
    from smv2d.bench.run import checkpoint_train_step_memory

    _measure_finished_rows(
        rows,
        TRAIN_STEP_MEMORY,
        "training-step memory",
        lambda ckpt: checkpoint_train_step_memory(ckpt, device=eval_device(device)),
        lambda res: f"{res['train_step_mb']:.0f} MiB allocator peak of a training step",
        notify,
    )


@contextlib.contextmanager
def row_lock(row: PlannedRow, wait: bool = True) -> Iterator[bool | None]:
    """Hold ``<row work dir>/.row.lock`` (an flock, released by the kernel if the holder dies) while the row
    runs, so that two `smv2d ablate` invocations on one work dir train each row once. Yields whether it had to
    wait for another process; with ``wait=False`` a row another process holds is not waited for: None."""
    row.work_dir.mkdir(parents=True, exist_ok=True)
    with open(row.work_dir / ".row.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            waited = False
        except BlockingIOError:
            if not wait:
                yield None
                return
            fcntl.flock(lock, fcntl.LOCK_EX)
            waited = True
        try:
            yield waited
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _run_row(row: PlannedRow, device: str, threads: int, gpu: int | None = None) -> float:
    """Train + evaluate one row in child processes (the same command lines as --print-commands); returns seconds."""
    row.work_dir.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "SMV2D_PARENT_PID": str(os.getpid()),
    }  # the children end with this process (smv2d.cli.app)
    if gpu is not None:
        env["CUDA_VISIBLE_DEVICES"] = str(gpu)
    log = row.work_dir / "ablate.log"
    start = time.perf_counter()
    exe = [sys.executable, "-m", "smv2d.cli.app"]
    with open(log, "a") as f:
        for cmd in (row.train_command(device), row.eval_command(eval_device(device))):
            if _STOPPING.is_set():
                raise AblationError(f"row {row.row.label!r} of {row.spec} interrupted before {cmd[1]} (log: {log})")
            f.write(f"$ {shlex.join(cmd)}\n")
            f.flush()
            proc = subprocess.Popen(exe + cmd[1:], stdout=f, stderr=subprocess.STDOUT, env=env)
            _CHILDREN.add(proc)
            if _STOPPING.is_set():  # Ctrl-C came between the check above and the add: the main thread missed it
                proc.terminate()
            try:
                rc = proc.wait()
            finally:
                _CHILDREN.discard(proc)
            if rc != 0:
                tail = log.read_text().strip().splitlines()[-1:] or [""]
                raise AblationError(
                    f"row {row.row.label!r} of {row.spec} failed ({cmd[1]} exited {rc}): "
                    f"{tail[0][:200]} (full log: {log})"
                )
    seconds = time.perf_counter() - start
    atomic_write_text(row.work_dir / "ablate_row.json", json.dumps({"wall_s": round(seconds, 1), "threads": threads}))
    return seconds


def row_label_key(spec: str, label: str, seed: int) -> str:
    """The name a row's wall time is also recorded under: after a change of the profile every row key is new, while
    the rows' relative times mostly hold."""
    return f"{spec}/{label}/seed{seed}"


def recorded_wall_times(report_dir: Path) -> dict[str, float]:
    """Row key -> its measured wall time (s), from the reports' csv files (``key`` and ``wall_s`` columns); also
    under ``row_label_key`` (``ablation``, ``row`` and ``seed`` columns), the fallback for a row whose key is new."""
    found: dict[str, float] = {}
    by_label: dict[str, float] = {}
    for path in sorted(Path(report_dir).glob("*.csv")):
        try:
            frame = pd.read_csv(path, usecols=lambda c: c in ("key", "wall_s", "ablation", "row", "seed"))
        except (ValueError, OSError, pd.errors.ParserError):
            continue
        if not {"key", "wall_s"} <= set(frame.columns):
            continue
        timed = frame[frame["wall_s"].notna()]
        found.update({str(k): float(w) for k, w in zip(timed["key"], timed["wall_s"])})
        if {"ablation", "row", "seed"} <= set(frame.columns):
            for spec, label, seed, w in zip(timed["ablation"], timed["row"], timed["seed"], timed["wall_s"]):
                if pd.notna(seed):
                    by_label.setdefault(row_label_key(str(spec), str(label), int(seed)), float(w))
    return {**by_label, **found}


def longest_first(rows: list[PlannedRow], expected: dict[str, float]) -> list[PlannedRow]:
    """The rows in the order they start: those whose time is unknown first (in plan order), then the longest
    measured first, so that with several jobs no long row starts last and runs alone at the end. A row's time is
    its key's, else that of the same spec, row label and seed (``row_label_key``)."""

    def expected_s(r: PlannedRow) -> float:
        return expected.get(r.key, expected.get(row_label_key(r.spec, r.row.label, r.seed), math.inf))

    return sorted(rows, key=lambda r: -expected_s(r))


def run(
    plans: dict[str, list[PlannedRow]],
    jobs: int = 1,
    device: str = "auto",
    on_update: Callable[[str, PlannedRow, str], None] | None = None,
    expected: dict[str, float] | None = None,
) -> list[AblationError]:
    """Run every unfinished row once (rows shared between specs run once), ``jobs`` at a time, longest first by
    ``expected`` (row key -> seconds, e.g. ``recorded_wall_times``); returns the failures (the other rows still
    run)."""
    unique = all_runs(plans)
    _STOPPING.clear()
    notify = on_update or (lambda *a: None)
    for r in unique.values():
        if is_finished(r):
            notify("cached", r, "")
    warm = [r for r in unique.values() if r.spec == WARM_START and not is_finished(r)]
    todo = longest_first([r for r in unique.values() if r.spec != WARM_START and not is_finished(r)], expected or {})
    threads = max(1, (os.cpu_count() or 1) // max(1, jobs))
    warm_threads = max(1, (os.cpu_count() or 1) // max(1, min(jobs, len(warm))))  # they run before the rows, alone
    failures: list[AblationError] = []
    gpus = _visible_gpus() if device != "cpu" else 0
    slots: queue.Queue[int] = queue.Queue()
    for slot in range(max(1, jobs)):
        slots.put(slot)

    def work(r: PlannedRow, wait: bool = True) -> PlannedRow | None:
        """Run ``r``; a row another smv2d process holds is waited for, or with ``wait=False`` returned at once
        (to come back to once the free rows are done)."""
        slot = slots.get()  # with several GPUs, concurrent rows go to different ones
        try:
            with row_lock(r, wait) as waited:
                if waited is None:
                    return r
                if is_finished(r):  # another invocation trained it while this one waited
                    notify("cached", r, "finished by another smv2d process")
                    return None
                if waited:
                    notify("resumed", r, "after another smv2d process released it")
                notify("start", r, "")
                seconds = _run_row(
                    r, device, warm_threads if r.spec == WARM_START else threads, slot % gpus if gpus > 1 else None
                )
                notify("done", r, f"{seconds / 60:.1f} min")
        except AblationError as e:
            failures.append(e)
            notify("failed", r, str(e))
        finally:
            slots.put(slot)
        return None

    def run_all(rows: list[PlannedRow]) -> None:
        """Two passes: the rows no other process holds, then (waiting) those another held, so that two `smv2d
        ablate` on one work dir split the rows between them instead of the second queueing behind the first."""
        held = [f.result() for f in [pool.submit(work, r, False) for r in rows]]
        for future in [pool.submit(work, r) for r in held if r is not None]:
            future.result()

    def blocked(r: PlannedRow) -> bool:  # its warm start failed: it cannot start
        if r.needs is None or is_finished(r.needs):
            return False
        failures.append(
            AblationError(f"row {r.row.label!r} of {r.spec} not run: its warm start {r.needs.work_dir} did not finish")
        )
        notify("failed", r, "its warm start did not finish")
        return True

    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    try:
        with sigterm_as_interrupt():  # SIGTERM (a cluster's preemption, `kill`) as Ctrl-C: the same clean stop
            run_all(warm)  # the shared image stages before the rows
            run_all([r for r in todo if not blocked(r)])
    except KeyboardInterrupt:
        _STOPPING.set()  # before the snapshot of the children: a child added after it sees the flag
        for proc in list(_CHILDREN):  # the rows' train / eval children stop with us (training writes its checkpoint)
            proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        done = sum(is_finished(r) for r in unique.values())
        raise Interrupted(
            f"interrupted: {done} of {len(unique)} row(s) finished and kept; run the same command "
            "again to resume (finished rows are cached, an interrupted row resumes from its last "
            "checkpoint)"
        ) from None
    pool.shutdown()
    return failures


def _visible_gpus() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def write_row_configs(plans: dict[str, list[PlannedRow]]) -> None:
    """Each row's resolved config beside its runs (for people reading a work dir)."""
    for r in all_runs(plans).values():
        if not (r.work_dir / "row.toml").exists():
            r.work_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(r.work_dir / "row.toml", to_toml(r.cfg))
