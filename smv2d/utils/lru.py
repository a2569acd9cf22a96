"""A least-recently-used cache bounded by bytes (ours, speed): the loader's decoded images and the frozen image
stage's features both keep what they computed while it fits, dropping the oldest first."""

from __future__ import annotations

import collections
from typing import Any, Callable, Hashable


class ByteBudgetLRU:
    def __init__(self, megabytes: int, size_of: Callable[[Any], int]):
        self.budget, self.used, self.hits, self.misses = megabytes * 2**20, 0, 0, 0
        self.size_of = size_of
        self.items: collections.OrderedDict[Hashable, Any] = collections.OrderedDict()

    def lookup(self, key: Hashable) -> Any | None:
        found = self.items.get(key)
        if found is None:
            self.misses += 1
            return None
        self.hits += 1
        self.items.move_to_end(key)
        return found

    def put(self, key: Hashable, value: Any) -> None:
        size = self.size_of(value)
        if size > self.budget or key in self.items:
            return
        self.items[key] = value
        self.used += size
        while self.used > self.budget:
            _, old = self.items.popitem(last=False)
            self.used -= self.size_of(old)

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
        found = self.lookup(key)
        if found is None:
            found = make()
            self.put(key, found)
        return found
