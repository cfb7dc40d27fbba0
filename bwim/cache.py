"""One cache mechanism for every built object bwim reuses: bounded, least recently used.

bwim builds costly objects once per *structure* and reuses them for every record of that
structure: the FE beam and its modes, the FE influence lines, the CasADi crossing graph and its
whole-crossing functions, the state-space model, the static solver and the moving-horizon
window problem.  Each lives in a :class:`StructureCache`, and every cache the package makes is
registered here, so a user (or a study, a script, a test) can see and empty all of them::

    import bwim.cache
    bwim.cache.info()     # {"crossing_graph": CacheInfo(hits=3, misses=1, size=1, maxsize=16), ...}
    bwim.cache.clear()    # every registered cache emptied; the next call rebuilds

A key holds what changes the structure of the built object (element count, sensor positions,
axle geometry, record length, window, solver options), never data: measured moments, noise,
weights or speeds are inputs of the built object, so two records of one structure share one
entry.  The on-disk library cache of the compiled backend (:mod:`bwim.model.compiled`,
``$BWIM_CACHE``) is separate: it outlives the process and is keyed on the generated code.

Entries are dropped least recently used first once a cache holds ``maxsize`` of them, so a
study that varies the structure (axle spacing, sensors, record lengths) keeps a bounded number.
A lock guards each cache's bookkeeping, so threads may share the caches; the build itself runs
outside the lock (two threads missing the same key at once may both build it; the first stored
entry is kept and returned to both).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
import threading
from typing import Callable, Hashable

__all__ = ["CacheInfo", "StructureCache", "caches", "clear", "get", "info"]


@dataclass(frozen=True)
class CacheInfo:
    """Counts of one cache: look-ups that found an entry (``hits``) or built one (``misses``),
    entries held (``size``) and the bound (``maxsize``)."""

    hits: int
    misses: int
    size: int
    maxsize: int


_REGISTRY: dict[str, "StructureCache"] = {}
_REGISTRY_LOCK = threading.Lock()


class StructureCache:
    """A bounded least-recently-used map from a structure key to the object built for it.

    Parameters
    ----------
    name : str
        The cache's name in :func:`info` (unique among registered caches).
    maxsize : int
        Entries kept (at least 1); inserting beyond it drops the least recently used entry.
    register : bool
        Register the cache for :func:`clear` and :func:`info` (default).  A private cache
        (``False``) is for tests of the mechanism itself.
    """

    def __init__(self, name: str, maxsize: int, register: bool = True):
        if not isinstance(name, str) or not name:
            raise ValueError(f"StructureCache: name must be a non-empty string, got {name!r}")
        _check_maxsize(name, maxsize)
        self.name = name
        self.maxsize = maxsize          # read (and checked) at every insertion: it may be lowered
        self._data: OrderedDict = OrderedDict()   # least recently used first
        self._lock = threading.Lock()
        self._hits = 0
        self._misses = 0
        if register:
            with _REGISTRY_LOCK:
                if name in _REGISTRY:
                    raise ValueError(f"StructureCache: a cache named {name!r} is already registered")
                _REGISTRY[name] = self

    def lookup(self, key: Hashable, build: Callable[[], object]) -> tuple[object, bool]:
        """The entry of ``key`` and whether it was cached; on a miss ``build()`` makes it.

        A hit makes the entry the most recently used; a miss stores the built entry and drops
        the least recently used ones beyond ``maxsize``.  An exception in ``build`` stores
        nothing (the miss is counted).
        """
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                self._hits += 1
                return self._data[key], True
            self._misses += 1
        value = build()                 # outside the lock: builds take seconds
        with self._lock:
            if key in self._data:       # another thread stored it meanwhile: keep one
                self._data.move_to_end(key)
                return self._data[key], False
            self._store(key, value)
        return value, False

    def get_or_build(self, key: Hashable, build: Callable[[], object]):
        """The entry of ``key``, built by ``build()`` on a miss (see :meth:`lookup`)."""
        return self.lookup(key, build)[0]

    def __contains__(self, key) -> bool:
        """Whether ``key`` has an entry (neither a hit nor a miss, recency unchanged)."""
        with self._lock:
            return key in self._data

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)

    def info(self) -> CacheInfo:
        """Hits, misses, size and maxsize of this cache."""
        with self._lock:
            return CacheInfo(self._hits, self._misses, len(self._data), self.maxsize)

    def clear(self) -> None:
        """Drop every entry and reset the counts."""
        with self._lock:
            self._data.clear()
            self._hits = 0
            self._misses = 0

    def _store(self, key, value) -> None:
        _check_maxsize(self.name, self.maxsize)
        self._data[key] = value
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)

    def __repr__(self) -> str:
        i = self.info()
        return (f"StructureCache({self.name!r}, maxsize={i.maxsize}: {i.size} entries, "
                f"{i.hits} hits, {i.misses} misses)")


def _check_maxsize(name, maxsize) -> None:
    if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
        raise ValueError(f"StructureCache {name!r}: maxsize must be a positive integer, got {maxsize!r}")


def _load_package_caches() -> None:
    """Import the modules that own caches, so :func:`info` and :func:`clear` see them all."""
    import bwim.estimators.geometry  # noqa: F401
    import bwim.estimators.mhe  # noqa: F401
    import bwim.estimators.static  # noqa: F401
    import bwim.influence  # noqa: F401
    import bwim.model.bridge  # noqa: F401
    import bwim.model.interaction  # noqa: F401
    import bwim.model.measurement  # noqa: F401
    import bwim.model.statespace  # noqa: F401


def caches() -> dict[str, StructureCache]:
    """Every registered cache by name."""
    _load_package_caches()
    with _REGISTRY_LOCK:
        return dict(_REGISTRY)


def get(name: str) -> StructureCache:
    """The registered cache called ``name``."""
    found = caches()
    if name not in found:
        raise ValueError(f"bwim.cache: no cache named {name!r}; the caches are {', '.join(sorted(found))}")
    return found[name]


def info() -> dict[str, CacheInfo]:
    """:class:`CacheInfo` of every registered cache, by name."""
    return {name: c.info() for name, c in caches().items()}


def clear() -> None:
    """Empty every registered cache (the next use of each structure rebuilds it)."""
    for c in caches().values():
        c.clear()
