"""JAX set-up shared by every module that computes: float64 and the compile cache.

The energy minimum is compared with scipy to 1e-6 relative and gradients with
finite differences, which float32 cannot support, so every vpcalib computation
runs in float64.

Compiled programs are kept in a persistent cache (``$VPCALIB_JAX_CACHE``,
default ``~/.cache/vpcalib/jax``; set it empty to disable) so that the CLI's
second start does not compile again: compilation is most of what a user waits
for on a cold start.

Every compiled program holds memory mappings until JAX drops it, and XLA:CPU
crashes at the kernel's per-process limit; :mod:`vpcalib.core.jit_memory`
keeps the process below it (installed here, so every stage has it).

XLA's options (:mod:`vpcalib.core.compile_options`) are put into
``XLA_FLAGS`` here, before JAX starts its backend.

Several processes may share one cache folder (commands run side by side, a
study's workers, the test suite's). JAX's file cache (``jax._src.lru_cache``,
without a size limit) writes an entry in place (``Path.write_bytes``), so a
process that looks the same program up meanwhile reads a truncated
executable, and a writer killed midway leaves one for good. Here its ``put``
writes a temporary file in the same folder and renames it over the entry
(:func:`_atomic_put`), so a reader sees no entry or a whole one; the first
writer's entry stays (as JAX does). With a size limit
(``jax_compilation_cache_max_size``) JAX locks the folder itself and its own
``put`` is kept.
"""
import os
import tempfile

from vpcalib.core import compile_options
from vpcalib.core.io import publish

compile_options.apply()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

_cache = os.environ.get("VPCALIB_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "vpcalib", "jax"))
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def _atomic_put(self, key: str, value: bytes) -> None:
    """``LRUCache.put`` publishing the entry by a rename (see the module doc)."""
    folder = str(self.path)
    if self.eviction_enabled or "://" in folder:
        return _jax_put(self, key, value)  # JAX's own (locked, or not a local folder)
    if not key:
        raise ValueError("key cannot be empty")
    path = os.path.join(folder, f"{key}-cache")
    if os.path.exists(path):
        return
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{key}.{os.getpid()}-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(value)
        publish(tmp, path)  # the mode JAX's own write gives (mkstemp's is 0600)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


try:  # JAX's private cache class (jax 0.4.3x-0.10); another JAX keeps its own put
    from jax._src.lru_cache import LRUCache as _LRUCache

    _jax_put = _LRUCache.put
    if getattr(_jax_put, "__name__", "") == "put":
        _LRUCache.put = _atomic_put
except (ImportError, AttributeError):
    pass

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vpcalib.core import jit_memory  # noqa: E402

jit_memory.install()


def atomic_cache_installed() -> bool:
    """Whether JAX's file cache publishes its entries by a rename here (see the module doc)."""
    try:
        from jax._src.lru_cache import LRUCache
    except ImportError:
        return False
    return LRUCache.put is _atomic_put


def host_array(x, dtype=None) -> jax.Array:
    """``jnp.asarray(x, dtype)`` for host data (NumPy arrays, lists, numbers).

    ``jnp.asarray`` of a NumPy array compiles a small program per shape and
    dtype (JAX's ``jit(stage)``, 30-150 ms each and too small for the
    persistent cache, so paid on every start); ``jax.device_put`` of the NumPy
    array makes the same array without compiling. Not for tracers.
    """
    return jax.device_put(np.asarray(x, dtype=dtype))


__all__ = ["jax", "jnp", "host_array", "atomic_cache_installed"]
