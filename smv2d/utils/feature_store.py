"""A frozen image stage's features on disk, shared between runs (ours, speed: `model.feature_cache_dir`).

The rows of an ablation that load one frozen backbone + FPN (the `synthetic` profile's warm start) would each
run it over every training sample once; with a store, the first run to see a sample writes its features and
every later run reads them. A store is a folder per identity: a hash of the image stage's weights (taken when
first used, after the starting weights are loaded) and of everything the features depend on besides (the
dataset and its world, input size and crop, the network's levels and precision), so that no other weights or
images ever read them. Files are written atomically; two runs writing the same sample write the same bytes.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from smv2d.utils.io import atomic_write_bytes


def weights_digest(module: nn.Module) -> str:
    """sha256 of a module's state (names, dtypes, shapes and values, in order)."""
    h = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


class FeatureStore:
    """Per sample token, the FPN features of its views as saved by ``put`` ({level: (N, C, h, w)})."""

    def __init__(self, root: str | Path, inputs: dict[str, Any]):
        self.root, self.inputs = Path(root), inputs
        self.folder: Path | None = None
        self.hits = self.misses = 0

    def bind(self, image_stage: nn.Module) -> Path:
        """The folder of these weights and inputs (computed once: the weights are frozen)."""
        if self.folder is None:
            identity = {"weights": weights_digest(image_stage), **self.inputs}
            key = hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:16]
            self.folder = self.root / key
            self.folder.mkdir(parents=True, exist_ok=True)
            identity_file = self.folder / "identity.json"
            if not identity_file.exists():
                atomic_write_bytes(identity_file, json.dumps(identity, indent=1, sort_keys=True, default=str).encode())
        return self.folder

    def _path(self, token: str) -> Path:
        assert self.folder is not None, "FeatureStore.bind(image_stage) first"
        return self.folder / f"{token}.pt"

    def lookup(self, token: str) -> dict[str, torch.Tensor] | None:
        path = self._path(token)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            found = torch.load(path, map_location="cpu", weights_only=True)
        except Exception:  # a file another process is replacing, or damaged: computed again
            self.misses += 1
            return None
        self.hits += 1
        return OrderedDict(found)

    def put(self, token: str, features: dict[str, torch.Tensor]) -> None:
        buffer = io.BytesIO()
        torch.save({name: f.detach().cpu().contiguous() for name, f in features.items()}, buffer)
        atomic_write_bytes(self._path(token), buffer.getbuffer())
