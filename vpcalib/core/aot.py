"""Traced programs kept on disk, so a warm start neither traces nor lowers.

JAX's persistent compile cache (:mod:`vpcalib.core._jax`) saves only the XLA
compilation: every process still traces the Python function to a jaxpr and
lowers it to StableHLO before it can look the compiled program up. For the
pose-table solver that is 0.85 s CPU of a 2.3 s warm ``vpcalib table``
(docs/speed.md). :func:`call` runs a jitted function as usual, but the first
time a program is needed it is exported (``jax.export``: the lowered StableHLO
and its input/output signature) and written beside the compile cache; a later
process reads it back (~2 ms), wraps it in a small jitted call (~0.15 s to
lower) whose XLA compilation comes from the persistent cache.

The file is found by a key of everything that selects the traced program:
the function's module and name, the static arguments, the argument tree
and every leaf's shape and dtype, the SHA-256 of the vpcalib package's
Python sources (an edited source, even a comment, traces afresh: never a
stale program), and the vpcalib, JAX, jaxlib and NumPy versions and the
backend. XLA's options are not in it: the persistent cache keys the
compilation on them. A file that cannot be read, or a function that cannot
be exported, falls back to the ordinary jitted call (same numbers).

Files are written atomically (a temporary file in the same folder, then
``os.replace``), so processes that export the same program at once each
publish a whole file and readers never see a partial one; the
:data:`MAX_FILES` newest are kept. The output tree is pickled (JAX's tree
definitions have no other serialisation): the folder is trusted like the
compile cache it lives in.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import tempfile
from pathlib import Path

import numpy as np

from vpcalib import __version__
from vpcalib.core._jax import jax

__all__ = ["call", "program_dir", "source_digest", "clear", "stats"]

_PACKAGE = Path(__file__).resolve().parent.parent
_FORMAT = 1
#: Programs kept in the folder (the newest; the table solver's file is 62 kB).
MAX_FILES = 64
_memo: dict = {}
_PLAIN = object()  # memo entry: this program is called plainly
_stats = {"exported": 0, "loaded": 0, "fallback": 0}
_digest: dict = {}


def program_dir(cache_dir: str | None = None) -> str | None:
    """The folder of exported programs (inside the compile cache); None without a cache."""
    cache = jax.config.jax_compilation_cache_dir if cache_dir is None else cache_dir
    return os.path.join(cache, "vpcalib-programs") if cache else None


def source_digest(root: str | os.PathLike = _PACKAGE) -> str:
    """SHA-256 (hex) of every ``*.py`` file under ``root``, names and contents (memoised per root)."""
    root = Path(root)
    if root in _digest:
        return _digest[root]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0")
        h.update(p.read_bytes() + b"\0")
    _digest[root] = h.hexdigest()
    return _digest[root]


def _key(fn, leaves, in_tree, static: dict) -> str:
    import jaxlib  # the installed version keys the program (import is free: jax has it loaded)

    parts = [str(_FORMAT), getattr(fn, "__module__", ""), getattr(fn, "__qualname__", repr(fn)),
             repr(sorted(static.items())), str(in_tree),
             ";".join(f"{np.shape(x)}:{jax.numpy.result_type(x)}:{getattr(x, 'weak_type', False)}"
                      for x in leaves),
             source_digest(), __version__, jax.__version__, jaxlib.__version__, np.__version__,
             jax.default_backend(), str(jax.config.jax_enable_x64)]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]


def _export(fn, leaves, in_tree, static):
    box = {}

    def flat(*xs):
        out = fn(*jax.tree_util.tree_unflatten(in_tree, xs), **static)
        ys, box["out_tree"] = jax.tree_util.tree_flatten(out)
        return ys

    exp = jax.export.export(jax.jit(flat))(*leaves)
    return exp, box["out_tree"]


def _write(path: str, exp, out_tree) -> None:
    data = pickle.dumps((_FORMAT, bytes(exp.serialize()), out_tree))
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
        _prune(os.path.dirname(path))
    except OSError:
        pass  # a read-only or full cache only loses the speed-up


def _prune(folder: str, keep: int = MAX_FILES) -> None:
    """Delete all but the ``keep`` newest programs (each source edit makes new ones)."""
    files = sorted((e.stat().st_mtime, e.path) for e in os.scandir(folder) if e.name.endswith(".jaxexport"))
    for _, p in files[:-keep]:
        try:
            os.unlink(p)  # a reader that loses it traces afresh
        except OSError:
            pass


def _read(path: str):
    try:
        with open(path, "rb") as f:
            fmt, blob, out_tree = pickle.loads(f.read())
        if fmt != _FORMAT:
            return None
        return jax.export.deserialize(bytearray(blob)), out_tree
    except Exception:  # missing, truncated, from another version: trace afresh
        return None


def call(fn, *args, cache_dir: str | None = None, **static):
    """``fn(*args, **static)``; its traced program is reused across processes.

    Parameters
    ----------
    fn : callable
        A jitted function (or any traceable one) of array pytrees.
    *args : pytrees of arrays
        Traced arguments (their shapes and dtypes select the program).
    cache_dir : str, optional
        The compile cache; default JAX's setting. ``""``: no files, the
        ordinary call.
    **static
        Static keyword arguments of ``fn`` (hashable, with a stable ``repr``:
        frozen dataclasses, numbers, strings).

    Returns
    -------
    What ``fn`` returns, equal to ``fn(*args, **static)`` (the same StableHLO
    compiled by the same XLA).
    """
    folder = program_dir(cache_dir)
    if folder is None:
        return fn(*args, **static)
    leaves, in_tree = jax.tree_util.tree_flatten(args)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return fn(*args, **static)  # called inside another trace: part of that program
    key = _key(fn, leaves, in_tree, static)
    entry = _memo.get(key)
    if entry is _PLAIN:
        return fn(*args, **static)
    if entry is None:
        path = os.path.join(folder, key + ".jaxexport")
        got = _read(path)
        if got is not None:
            _stats["loaded"] += 1
        else:
            try:
                got = _export(fn, leaves, in_tree, static)
            except Exception:  # e.g. a host callback cannot be exported: the ordinary call
                _stats["fallback"] += 1
                _memo[key] = _PLAIN
                return fn(*args, **static)
            _stats["exported"] += 1
            _write(path, *got)
        exp, out_tree = got
        entry = _memo[key] = (jax.jit(exp.call), out_tree)
    run, out_tree = entry
    return jax.tree_util.tree_unflatten(out_tree, run(*leaves))


def clear() -> None:
    """Forget the programs held in this process (files stay)."""
    _memo.clear()


def stats() -> dict:
    """``{"exported", "loaded", "fallback"}`` counts of this process."""
    return dict(_stats)
