"""Checkpoints: tensors and plain types only (loaded with ``torch.load(weights_only=True)``, so a
checkpoint can never execute code), written atomically (temp file + rename)."""

from __future__ import annotations

import io
import os
import random
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import torch

from smv2d.errors import CheckpointError
from smv2d.model.memory import FrameMemory
from smv2d.utils.io import atomic_path, atomic_write_bytes

FORMAT = 1


def git_commit(cwd: str | Path | None = None) -> str:
    """The commit of the code that runs (with '+dirty' for uncommitted changes outside reports/, whose files are
    outputs), or 'unknown'."""
    here = Path(cwd or Path(__file__).resolve().parent)
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ":/", ":(top,exclude)reports"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": _numpy_state(), "python": _python_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), int(pos), int(has_gauss), float(gauss)))
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in internal.tolist()), None if gauss is None else float(gauss)))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _numpy_state():
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return [kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(gauss)]


def _python_state():
    version, internal, gauss = random.getstate()
    return [version, torch.tensor(internal, dtype=torch.int64), gauss]


def memory_to_state(memory: list[FrameMemory | None]) -> list[dict[str, Any] | None]:
    return [None if m is None else {k: v for k, v in m.__dict__.items()} for m in memory]


def memory_from_state(state: list[dict[str, Any] | None]) -> list[FrameMemory | None]:
    return [None if s is None else FrameMemory(**{**s, "image_size": tuple(s["image_size"])}) for s in state]


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    path = Path(path)
    try:
        # serialised in memory first: torch names the zip's inner folder after the file it writes, and the
        # temp file's name is random, so writing it directly would give two identical states different bytes
        buffer = io.BytesIO()
        torch.save({"format": FORMAT, **payload}, buffer)
        atomic_write_bytes(path, buffer.getbuffer())
    except (OSError, RuntimeError) as e:  # torch reports a full disk as a RuntimeError from its zip writer
        free = shutil.disk_usage(path.parent).free / 2**20 if path.parent.exists() else float("nan")
        raise CheckpointError(
            f"{path}: could not write the checkpoint ({type(e).__name__}: {str(e)[:160]}); "
            f"{free:.0f} MiB free on that disk. The previous checkpoint is untouched."
        ) from None
    return path


def link_checkpoint(source: Path, alias: Path) -> Path:
    """Point ``alias`` (latest.pth) at ``source`` atomically: a hard link where the file system allows one (no
    second copy on disk), else a copy."""
    with atomic_path(alias) as tmp:
        tmp.unlink()
        try:
            os.link(source, tmp)
        except OSError:
            shutil.copyfile(source, tmp)
    return alias


def remove_stale_temps(work_dir: Path) -> list[Path]:
    """Delete the temp files a kill left behind in a work dir (``.<name>.<random>.tmp`` of the atomic writes:
    up to a whole checkpoint each); run when a training starts or resumes there."""
    stale = [p for p in Path(work_dir).glob(".*.tmp") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def prune_checkpoints(work_dir: Path, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` numbered checkpoints (iter_XXXXXXX.pth); 0 keeps them all."""
    numbered = sorted(work_dir.glob("iter_*.pth"))
    doomed = numbered[:-keep] if keep > 0 else []
    for path in doomed:
        path.unlink(missing_ok=True)
    return doomed


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, or a pickle that is not plain data
        raise CheckpointError(f"{path}: not a readable smv2d checkpoint ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT or "model" not in ckpt or "config" not in ckpt:
        raise CheckpointError(f"{path}: not an smv2d checkpoint (expected keys format={FORMAT}, model, config)")
    return upgrade_checkpoint(ckpt)


LEGACY_KEYS = {
    "query_content.": "queries.content.",
    "fixed_reference": "queries.reference",
    "fixed_content": "queries.content",
}
"""State-dict keys of the layout before the query generator became a module (up to 44de846) -> today's."""


INTRODUCED_FIELDS = {"detector_strides": [8, 16, 32]}
"""``model`` fields added after checkpoints were written -> the value every checkpoint without it was built with
(the field's default is the paper's, which those models did not have)."""


def upgrade_checkpoint(ckpt: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint of an earlier layout in today's: its weights renamed by ``LEGACY_KEYS`` (fixed-query models also
    carried an unused ``query_content`` layer, dropped), its config without the retired fields that it leaves at
    today's behaviour (``RETIRED_FIELDS``; any other value stays, and loading the config then names it) and with
    the fields introduced since at the value it was built with (``INTRODUCED_FIELDS``)."""
    from smv2d.config.schema import RETIRED_FIELDS

    state = ckpt["model"]
    fixed = "fixed_reference" in state
    renamed = {}
    for key, value in state.items():
        if fixed and key.startswith("query_content."):
            continue
        new = next((new + key[len(old) :] for old, new in LEGACY_KEYS.items() if key.startswith(old)), key)
        renamed[new] = value
    model_cfg = ckpt["config"].get("model", {}) if isinstance(ckpt["config"], dict) else {}
    for key, (keep, _) in RETIRED_FIELDS.items():
        name = key.split(".", 1)[1]
        if name in model_cfg and model_cfg[name] == keep:
            del model_cfg[name]
    if model_cfg:
        for name, value in INTRODUCED_FIELDS.items():
            model_cfg.setdefault(name, value)
    return {**ckpt, "model": renamed}
