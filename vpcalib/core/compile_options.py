"""The XLA compiler options of vpcalib's programs, in one place (issue 20).

On the CPU a user mostly waits for XLA compiling, not for running, so an
option that cuts compile time at equal run time and equal numbers is worth
it. Measured per program (docs/speed.md, "Compiler options";
``scripts/bench_compile.py --options``): ``xla_cpu_use_fusion_emitters=false``
(XLA:CPU's classic loop emitters instead of the newer MLIR fusion emitters)
cut the XLA compile CPU time of every big program by 30-40 % (table solver
3.4 -> 2.0 s, polished solve 7.2 -> 4.4 s, calibration Jacobian 4.4 -> 3.0 s)
at the same run time, the results equal to rounding (1e-13 relative; a
converged gradient norm, itself rounding noise, to 1e-10). Lowering the
backend optimisation level (``xla_backend_optimization_level=0``) also cut
compile time but ran the table solve 3.5x slower, which a warm start pays
every time; ``xla_llvm_disable_expensive_passes`` gave nothing.

The options go into ``XLA_FLAGS`` before JAX starts its backend
(:mod:`vpcalib.core._jax` calls :func:`apply`), so they reach every program
that any stage jits, including the tiny eager ones; JAX's persistent cache
keys compiled programs on ``XLA_FLAGS``, so a cached program is never one
compiled under other options. They are set only on the jaxlib minor version
they were measured on (an unknown flag aborts XLA) and never over a flag the
user set; ``VPCALIB_XLA_DEFAULTS=0`` leaves ``XLA_FLAGS`` alone.

A program that needs options of its own (none does now) passes
:func:`compiler_options` to ``jax.jit(..., compiler_options=...)``.
"""
from __future__ import annotations

import os
import sys

__all__ = ["CPU_FLAGS", "MEASURED_JAXLIB", "PROGRAM_OPTIONS", "xla_flags", "apply", "compiler_options"]

#: XLA flags for every program (name -> value as XLA_FLAGS spells it).
CPU_FLAGS = {"xla_cpu_use_fusion_emitters": "false"}
#: The jaxlib (major, minor) the flags were measured on.
MEASURED_JAXLIB = (0, 10)
#: Per-program extra options for ``jax.jit(compiler_options=...)``: none wins
#: over the defaults above on the measured programs.
PROGRAM_OPTIONS: dict[str, dict] = {}


def xla_flags(current: str, jaxlib_version: str) -> str:
    """``XLA_FLAGS`` with :data:`CPU_FLAGS` added where the user set no value.

    ``jaxlib_version``: e.g. ``"0.10.2"``; on any other minor version than
    :data:`MEASURED_JAXLIB` ``current`` is returned unchanged.
    """
    try:
        major_minor = tuple(int(x) for x in jaxlib_version.split(".")[:2])
    except ValueError:
        return current
    if major_minor != MEASURED_JAXLIB:
        return current
    have = {f.split("=")[0].lstrip("-") for f in current.split()}
    extra = [f"--{k}={v}" for k, v in CPU_FLAGS.items() if k not in have]
    return " ".join([current.strip()] + extra).strip() if extra else current


def apply(environ=None) -> bool:
    """Add the options to ``XLA_FLAGS`` unless JAX's backend has started; returns whether it set them."""
    environ = os.environ if environ is None else environ
    if environ.get("VPCALIB_XLA_DEFAULTS", "1") == "0":
        return False
    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is not None and xb.backends_are_initialized():
        return False  # too late for this process: the flags would key the cache without taking effect
    import jaxlib.version  # small (5 ms); jax itself is not imported yet

    new = xla_flags(environ.get("XLA_FLAGS", ""), jaxlib.version.__version__)
    if new == environ.get("XLA_FLAGS", ""):
        return False
    environ["XLA_FLAGS"] = new
    return True


def compiler_options(program: str) -> dict | None:
    """Extra ``compiler_options`` of ``program`` for ``jax.jit``; None if it has none."""
    return PROGRAM_OPTIONS.get(program) or None
