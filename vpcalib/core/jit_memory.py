"""Keep XLA:CPU inside the kernel's limit on memory mappings (issue 25).

XLA:CPU JIT-links every compiled kernel into pages of its own: about three
memory mappings (code, read-only data, data) a kernel, some 800 for one
pose-table solve, and they live as long as JAX keeps the executable in its
in-memory caches. Linux caps a process at ``vm.max_map_count`` mappings
(65530 by default). At the cap LLVM's section memory manager cannot map
memory and XLA kills the process: ``LLVM ERROR: Unable to allocate section
memory`` (abort), or a segmentation fault while the persistent compile cache
serialises an executable. vpcalib's test suite, one process compiling some
hundreds of programs, reached it after ~190 tests; a long ``vpcalib demo`` or
a study of many players in one process would too.

This is a limit of XLA:CPU's JIT (it neither reuses pages across kernels nor
fails cleanly); the same failure is reported for long CPU JAX runs
(pasteurlabs/mosaic#15: "LLVM compilation error: Cannot allocate memory" from
``contiguous_section_memory_manager``) and for LLVM JITs in general
(JuliaLang/julia#49745: more mappings than ``vm.max_map_count``). vpcalib
works around it here, once for every stage:

* after each compilation and each load from the persistent cache (JAX's
  monitoring events) the process's mappings are counted; above
  :data:`RELEASE_FRACTION` of the limit, JAX's in-memory caches are dropped
  (``jax.clear_caches``), which releases the executables' mappings; a program
  needed again is reloaded from the persistent cache (or recompiled);
* if the process is still above :data:`REFUSE_FRACTION` after that (the
  mappings are held by something else), :class:`MapLimitError` says so and
  how to raise the limit, instead of letting XLA crash.

``VPCALIB_MAP_RELEASE_FRACTION`` overrides the release threshold (tests use a
tiny one to exercise the release on every compilation).
"""
from __future__ import annotations

import gc
import os
import sys

__all__ = ["MapLimitError", "map_count", "map_limit", "release_if_crowded", "install",
           "RELEASE_FRACTION", "REFUSE_FRACTION"]

#: Drop compiled programs when the process holds this fraction of the limit.
RELEASE_FRACTION = float(os.environ.get("VPCALIB_MAP_RELEASE_FRACTION", "0.5"))
#: Refuse to go on above this fraction after a release (XLA would crash soon).
REFUSE_FRACTION = 0.85
_EVENTS = ("/jax/core/compile/backend_compile_duration", "/jax/compilation_cache/cache_retrieval_time_sec")
_stats = {"releases": 0, "peak": 0, "events": 0, "last": 0}


class MapLimitError(RuntimeError):
    """The process is about to exceed the kernel's limit on memory mappings."""


def map_count() -> int:
    """Memory mappings this process holds (lines of ``/proc/self/maps``; -1 if unknown)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return -1


def map_limit() -> int | None:
    """The kernel's per-process limit (``vm.max_map_count``), or None where there is none to read."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


_LIMIT = map_limit()


def release_if_crowded(fraction: float | None = None) -> bool:
    """Drop JAX's compiled programs if this process holds more than
    ``fraction`` (default :data:`RELEASE_FRACTION`) of its mapping limit.

    Returns whether it released. Raises :class:`MapLimitError` when the
    process is still above :data:`REFUSE_FRACTION` of the limit afterwards.
    """
    if _LIMIT is None:
        return False
    n = map_count()
    _stats["peak"] = max(_stats["peak"], n)
    _stats["last"] = n
    if n < (RELEASE_FRACTION if fraction is None else fraction) * _LIMIT:
        return False
    import jax

    jax.clear_caches()
    gc.collect()
    _stats["releases"] += 1
    after = _stats["last"] = map_count()
    if after > REFUSE_FRACTION * _LIMIT:
        raise MapLimitError(
            f"this process holds {after} memory mappings of the kernel's limit of {_LIMIT} "
            f"(vm.max_map_count) even after releasing compiled programs; XLA would crash "
            f"(fix: raise the limit, e.g. `sysctl -w vm.max_map_count=262144`, or run fewer "
            f"stages in one process)")
    return True


def _on_event(event: str, duration_secs: float, **kwargs) -> None:
    if event not in _EVENTS:
        return
    # Counting reads /proc/self/maps (5-25 ms); below half the release
    # threshold one compilation adds at most a few thousand mappings, so every
    # 8th will do (relative to the threshold: a low one is checked every time).
    _stats["events"] += 1
    if _stats["last"] < 0.5 * RELEASE_FRACTION * (_LIMIT or 0) and _stats["events"] % 8 != 1:
        return
    release_if_crowded()


def stats() -> dict:
    """``{"releases", "peak", "events", "last"}``: releases so far, the highest
    and the last count seen, compilation events observed."""
    return dict(_stats)


_installed = False


def install() -> None:
    """Check after every compilation and cache load (idempotent)."""
    global _installed
    if _installed or _LIMIT is None or not sys.platform.startswith("linux"):
        return
    from jax import monitoring

    monitoring.register_event_duration_secs_listener(_on_event)
    _installed = True
