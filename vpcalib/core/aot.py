"""Traced and compiled programs kept on disk, so a warm start neither traces, lowers nor compiles.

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
and every leaf's shape and dtype, the SHA-256 of the Python sources the
program can depend on (an edited source, even a comment, traces afresh:
never a stale program), and the vpcalib, JAX, jaxlib and NumPy versions and
the backend. A function of ``vpcalib.core`` can depend only on
``vpcalib/core`` (core imports no stage: tests/test_architecture.py), so its
programs are keyed on that folder's sources; any other function's on the
whole package's. XLA's options are not in it: the persistent cache keys the
compilation on them. A file that cannot be read, or a function that cannot
be exported, falls back to the ordinary jitted call (same numbers).

Beside it the compiled executable itself is kept (``*.xlaexe``,
``jax.experimental.serialize_executable``), keyed on the program's key plus
what selects XLA's code: ``XLA_FLAGS``, the backend's platform and version,
the device kind and count, and the host CPU (its model and instruction-set
flags: XLA:CPU compiles for the CPU it runs on, and a cache folder may be
shared by several machines). A warm process loads it (~0.1 s) and calls it
directly: no lowering of the wrapper and no lookup in JAX's cache (0.26 s of
the table's warm start). Only an executable compiled in this process is
written: one that JAX's cache loaded cannot be serialised again whole
(jaxlib 0.10: it then fails at run time, "Function bitcast_concatenate_fusion
not found"), so after a JAX-cache hit no ``.xlaexe`` is written and the
program is served as before. Before loading, LAPACK's kernels are registered
(``jax._src.lax.linalg.initialize_lapack``, what lowering does otherwise: an
executable calling an unregistered kernel crashes). A file that cannot be
read or loaded falls back to the export, then to the plain call. Loaded
executables are dropped by ``jax.clear_caches()`` like JAX's own
(:mod:`vpcalib.core.jit_memory` relies on that to release memory mappings).

Exports also ship inside the package (``vpcalib/data/programs``, written by
``scripts/ship_programs.py``): a cold start whose key matches one (the same
core sources and versions) skips tracing and lowering too (~1 s of the
table's ~3.5 s cold start; docs/speed.md). They are read only, never written
at run time; one whose key does not match is simply not found.

Files are written atomically (a temporary file in the same folder, then
``os.replace``), so processes that export the same program at once each
publish a whole file and readers never see a partial one; the
:data:`MAX_FILES` newest of each kind are kept. Tree definitions are pickled
(JAX's have no other serialisation), executables are native code: the folder
is trusted like the compile cache it lives in.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import platform
import tempfile
import zlib
from pathlib import Path

import numpy as np

from vpcalib import __version__
from vpcalib.core import jit_memory
from vpcalib.core._jax import jax

__all__ = ["call", "program_dir", "source_digest", "sources_of", "CORE", "SHIPPED", "executable_key", "host_cpu", "clear", "stats"]

_PACKAGE = Path(__file__).resolve().parent.parent
#: ``vpcalib/core``: the sources its functions can depend on.
CORE = Path(__file__).resolve().parent
#: Exports shipped with the package (read only; ``scripts/ship_programs.py`` writes them).
SHIPPED = _PACKAGE / "data" / "programs"
_FORMAT = 1
_EXE_FORMAT = 1
#: Programs kept in the folder, of each kind (the newest; the table solver's
#: export is 66 kB, its executable 0.21 MB compressed).
MAX_FILES = 64


class _Memo(dict):
    """This process's programs; ``jax.clear_caches()`` clears it (it holds executables)."""

    __hash__ = object.__hash__  # one object, weakly referenced by JAX's cache registry
    __eq__ = object.__eq__

    def cache_clear(self):
        self.clear()

    def cache_info(self):
        return len(self)

    def cache_keys(self):
        return list(self)


_memo = _Memo()
try:  # so that jax.clear_caches() (jit_memory's release) drops our executables too
    from jax._src.util import register_cache as _register_cache

    _register_cache(_memo, "vpcalib.core.aot")
except (ImportError, AttributeError):  # another JAX: cleared only by clear()
    pass
_PLAIN = object()  # memo entry: this program is called plainly
_stats = {"exported": 0, "loaded": 0, "shipped": 0, "fallback": 0, "exe_loaded": 0, "exe_written": 0,
          "exe_failed": 0}
_digest: dict = {}
_hits = [0]  # JAX persistent-cache hits so far in this process


def _on_event(event: str, **kwargs) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _hits[0] += 1


jax.monitoring.register_event_listener(_on_event)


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


def sources_of(fn, in_tree=None, static: dict | None = None) -> Path:
    """The folder whose Python sources ``fn``'s programs can depend on: ``vpcalib/core`` where
    ``fn``, every node type of the argument tree ``in_tree`` and every static argument's type are
    core's (or Python's, NumPy's, JAX's); else the whole package (a class defined in a stage and
    passed to a core function is traced too)."""
    def ours(t) -> bool:
        module = getattr(t, "__module__", "") or ""
        return not module.startswith("vpcalib") or module.startswith("vpcalib.core.")

    module = getattr(fn, "__module__", "") or ""
    if not module.startswith("vpcalib.core."):
        return _PACKAGE
    types = [type(v) for v in (static or {}).values()]
    todo = [in_tree] if in_tree is not None else []
    while todo:
        td = todo.pop()
        node = td.node_data()
        if node is not None:
            types.append(node[0])
        todo += td.children()
    return CORE if all(ours(t) for t in types) else _PACKAGE


def _key(fn, leaves, in_tree, static: dict) -> str:
    import jaxlib  # the installed version keys the program (import is free: jax has it loaded)

    parts = [str(_FORMAT), getattr(fn, "__module__", ""), getattr(fn, "__qualname__", repr(fn)),
             repr(sorted(static.items())), str(in_tree),
             ";".join(f"{np.shape(x)}:{jax.numpy.result_type(x)}:{getattr(x, 'weak_type', False)}"
                      for x in leaves),
             source_digest(sources_of(fn, in_tree, static)), __version__, jax.__version__, jaxlib.__version__, np.__version__,
             jax.default_backend(), str(jax.config.jax_enable_x64)]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]


def host_cpu() -> str:
    """The host CPU's model and instruction-set flags (Linux ``/proc/cpuinfo``), else ``platform``'s."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read(65536)
        fields = {}
        for line in text.split("\n\n")[0].splitlines():
            k, _, v = line.partition(":")
            fields[k.strip()] = v.strip()
        got = " ".join(fields.get(k, "") for k in ("vendor_id", "model name", "flags", "Features"))
        if got.strip():
            return got
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def executable_key(key: str) -> str:
    """The compiled executable's key: the program's ``key`` and what selects XLA's code."""
    dev = jax.devices()[0]
    client = dev.client
    parts = [key, str(_EXE_FORMAT), os.environ.get("XLA_FLAGS", ""), client.platform,
             client.platform_version, dev.device_kind, str(jax.device_count()), host_cpu()]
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
    _publish(path, pickle.dumps((_FORMAT, bytes(exp.serialize()), out_tree)), ".jaxexport")


def _publish(path: str, data: bytes, suffix: str) -> None:
    """Write ``data`` to ``path`` atomically, then prune the folder's ``*suffix`` files."""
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
        _prune(os.path.dirname(path), suffix=suffix)
    except OSError:
        pass  # a read-only or full cache only loses the speed-up


def _prune(folder: str, keep: int = MAX_FILES, suffix: str = ".jaxexport") -> None:
    """Delete all but the ``keep`` newest ``*suffix`` files (each source edit makes new ones)."""
    files = []
    for e in os.scandir(folder):
        if e.name.endswith(suffix):
            try:
                files.append((e.stat().st_mtime, e.path))
            except OSError:  # pruned by another process meanwhile
                pass
    files.sort()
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


def _write_exe(path: str, compiled, out_tree) -> None:
    from jax.experimental import serialize_executable  # small; only when an executable is written

    try:
        blob, c_in, c_out = serialize_executable.serialize(compiled)
        # zlib level 1: the table solver's 0.88 MB become 0.21 MB, 3 ms to inflate
        data = zlib.compress(pickle.dumps((_EXE_FORMAT, blob, c_in, c_out, out_tree)), 1)
    except Exception:  # this executable cannot be serialised: served from the export
        _stats["exe_failed"] += 1
        return
    _publish(path, data, ".xlaexe")
    _stats["exe_written"] += 1


def _read_exe(path: str):
    """(compiled, out_tree) of an executable file, or None (missing, damaged, from elsewhere)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    from jax.experimental import serialize_executable  # small; only when an executable is read

    jit_memory.release_if_crowded()  # room for its mappings (a load sends no event); may refuse
    try:
        fmt, blob, c_in, c_out, out_tree = pickle.loads(zlib.decompress(data))
        if fmt != _EXE_FORMAT:
            return None
        from jax._src.lax import linalg  # LAPACK kernels: registered by lowering, needed to run

        linalg.initialize_lapack()
        return serialize_executable.deserialize_and_load(blob, c_in, c_out), out_tree
    except Exception:
        _stats["exe_failed"] += 1
        return None


def _build(fn, leaves, in_tree, static, key: str, folder: str):
    """The memo entry of a program not in memory: (callable of the leaves, out_tree) or _PLAIN."""
    exe_path = os.path.join(folder, executable_key(key) + ".xlaexe")
    got = _read_exe(exe_path)
    if got is not None:
        _stats["exe_loaded"] += 1
        return got
    path = os.path.join(folder, key + ".jaxexport")
    got = _read(path)
    if got is not None:
        _stats["loaded"] += 1
    elif (got := _read(str(SHIPPED / (key + ".jaxexport")))) is not None:
        _stats["shipped"] += 1
    else:
        try:
            got = _export(fn, leaves, in_tree, static)
        except Exception:  # e.g. a host callback cannot be exported: the ordinary call
            _stats["fallback"] += 1
            return _PLAIN
        _stats["exported"] += 1
        _write(path, *got)
    exp, out_tree = got
    run = jax.jit(exp.call)
    try:
        hits = _hits[0]
        compiled = run.lower(*leaves).compile()
    except Exception:  # e.g. arguments the export's signature refuses: the jitted wrapper decides
        return run, out_tree
    if _hits[0] == hits:  # compiled here, not loaded from JAX's cache: whole, so it may be kept
        _write_exe(exe_path, compiled, out_tree)
    return compiled, out_tree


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
        entry = _memo[key] = _build(fn, leaves, in_tree, static, key, folder)
        if entry is _PLAIN:
            return fn(*args, **static)
    run, out_tree = entry
    return jax.tree_util.tree_unflatten(out_tree, run(*leaves))


def clear() -> None:
    """Forget the programs held in this process (files stay)."""
    _memo.clear()


def stats() -> dict:
    """Counts of this process: programs ``exported``, ``loaded`` (exports read), ``shipped`` (read
    from the package's :data:`SHIPPED`), called plainly
    (``fallback``), executables ``exe_loaded``, ``exe_written``, ``exe_failed`` (unreadable or
    not serialisable)."""
    return dict(_stats)
