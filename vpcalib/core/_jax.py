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
"""
import os

from vpcalib.core import compile_options

compile_options.apply()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

_cache = os.environ.get("VPCALIB_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "vpcalib", "jax"))
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from vpcalib.core import jit_memory  # noqa: E402

jit_memory.install()


def host_array(x, dtype=None) -> jax.Array:
    """``jnp.asarray(x, dtype)`` for host data (NumPy arrays, lists, numbers).

    ``jnp.asarray`` of a NumPy array compiles a small program per shape and
    dtype (JAX's ``jit(stage)``, 30-150 ms each and too small for the
    persistent cache, so paid on every start); ``jax.device_put`` of the NumPy
    array makes the same array without compiling. Not for tracers.
    """
    return jax.device_put(np.asarray(x, dtype=dtype))


__all__ = ["jax", "jnp", "host_array"]
