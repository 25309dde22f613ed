"""A small least-recently-used cache in front of a loader (images, depth maps read from disk)."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class LRUCache(Generic[K, V]):
    """``get(key)`` returns ``load(key)``, keeping the ``size`` most recently used results.

    >>> cache = LRUCache(lambda k: k * 2, size=1)
    >>> cache.get(3), cache.get(3), len(cache)
    (6, 6, 1)
    """

    def __init__(self, load: Callable[[K], V], size: int) -> None:
        self._load, self.size = load, max(1, int(size))
        self._items: OrderedDict[K, V] = OrderedDict()

    def get(self, key: K) -> V:
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = self._load(key)
        self._items[key] = value
        if len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._items)
