"""Say a thing once per process: a data quirk that holds for a whole copy is reported at its first sight."""

from __future__ import annotations

import warnings
from typing import Hashable

_SAID: set[Hashable] = set()


def warn_once(key: Hashable, message: str, stacklevel: int = 3) -> None:
    """``warnings.warn(message)`` the first time ``key`` is seen in this process."""
    if key not in _SAID:
        _SAID.add(key)
        warnings.warn(message, stacklevel=stacklevel)


def forget(prefix: str) -> None:
    """Forget the keys that are tuples starting with ``prefix`` (tests that expect the warning again)."""
    for key in [k for k in _SAID if isinstance(k, tuple) and k and k[0] == prefix]:
        _SAID.discard(key)
