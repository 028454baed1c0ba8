"""JAX set-up shared by every module that computes: float64 on, one place.

The energy minimum is compared with scipy to 1e-6 relative and gradients with
finite differences, which float32 cannot support, so every vpcalib computation
runs in float64.
"""
import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp"]
