"""vpcalib.core.aot: exported programs reused across processes, never stale."""
import os
import subprocess
import sys
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from vpcalib.core import aot
from vpcalib.core._jax import jax, jnp

ROOT = Path(__file__).resolve().parent.parent
_traced = []


class Pair(NamedTuple):
    x: jax.Array
    w: jax.Array


@partial(jax.jit, static_argnames=("power",))
def _f(p: Pair, s, power: int = 2):
    _traced.append(power)  # runs only while tracing
    return {"y": jnp.sum(p.w * p.x ** power) * s, "z": jnp.cumsum(p.x)}


def _args(n=5):
    return Pair(jnp.linspace(0.1, 1.0, n), jnp.arange(1.0, n + 1.0)), jnp.asarray(3.0)


def _equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) and all(
        np.array_equal(np.asarray(u), np.asarray(v)) for u, v in zip(la, lb))


def test_same_result_and_a_fresh_process_state_does_not_trace(tmp_path):
    aot.clear()
    direct = _f(*_args(), power=3)
    got = aot.call(_f, *_args(), cache_dir=str(tmp_path), power=3)
    assert _equal(got, direct)
    files = list((tmp_path / "vpcalib-programs").glob("*.jaxexport"))
    assert len(files) == 1
    # as a new process: nothing in memory, the program is read from the file
    aot.clear()
    jax.clear_caches()
    n = len(_traced)
    before = aot.stats()
    again = aot.call(_f, *_args(), cache_dir=str(tmp_path), power=3)
    assert len(_traced) == n, "the Python function was traced again"
    assert aot.stats()["loaded"] == before["loaded"] + 1
    assert aot.stats()["exported"] == before["exported"]
    assert _equal(again, direct)


def test_other_shapes_and_static_arguments_are_other_programs(tmp_path):
    aot.clear()
    aot.call(_f, *_args(5), cache_dir=str(tmp_path), power=2)
    aot.call(_f, *_args(7), cache_dir=str(tmp_path), power=2)
    r = aot.call(_f, *_args(5), cache_dir=str(tmp_path), power=4)
    assert len(list((tmp_path / "vpcalib-programs").glob("*.jaxexport"))) == 3
    assert _equal(r, _f(*_args(5), power=4))


def test_a_damaged_file_is_traced_afresh(tmp_path):
    aot.clear()
    aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    (path,) = (tmp_path / "vpcalib-programs").glob("*.jaxexport")
    path.write_bytes(path.read_bytes()[:50])
    aot.clear()
    jax.clear_caches()
    n = len(_traced)
    got = aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    assert len(_traced) == n + 1
    assert _equal(got, _f(*_args(), power=2))
    assert path.stat().st_size > 50  # rewritten whole


def test_no_cache_is_the_plain_call(tmp_path):
    got = aot.call(_f, *_args(), cache_dir="", power=2)
    assert _equal(got, _f(*_args(), power=2))


def test_the_source_digest_changes_with_any_source_edit(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    d0 = aot.source_digest(pkg)
    aot._digest.clear()
    (pkg / "sub" / "b.py").write_text("y = 2  # comment\n")
    assert aot.source_digest(pkg) != d0
    aot._digest.clear()


_CHILD = """
import sys
from functools import partial
import numpy as np
from vpcalib.core import aot
from vpcalib.core._jax import jax, jnp
@partial(jax.jit, static_argnames=("k",))
def g(x, k):
    return jnp.tanh(x * k).sum() + jnp.sin(x)[k]
x = jnp.linspace(0.0, 1.0, 9)
r = aot.call(g, x, cache_dir=sys.argv[1], k=3)
assert np.array_equal(np.asarray(r), np.asarray(g(x, k=3))), "differs"
print("OK", aot.stats())
"""


def test_processes_at_once_on_one_empty_folder(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), VPCALIB_JAX_CACHE=str(tmp_path))
    procs = [subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path)], env=env, cwd=str(ROOT),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
        assert out.startswith("OK")
    assert len(list((tmp_path / "vpcalib-programs").glob("*.jaxexport"))) == 1
    assert not list((tmp_path / "vpcalib-programs").glob(".tmp-*"))
    # a later process loads what they published
    out = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path)], env=env, cwd=str(ROOT),
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "'loaded': 1" in out.stdout


@pytest.mark.parametrize("current,version,expect", [
    ("", "0.10.2", "--xla_cpu_use_fusion_emitters=false"),
    ("--xla_cpu_use_fusion_emitters=true", "0.10.2", "--xla_cpu_use_fusion_emitters=true"),
    ("--xla_dump_to=/tmp/x", "0.10.0", "--xla_dump_to=/tmp/x --xla_cpu_use_fusion_emitters=false"),
    ("", "0.4.30", ""),
    ("", "weird", ""),
])
def test_xla_flags_only_where_measured_and_never_over_the_user(current, version, expect):
    from vpcalib.core.compile_options import xla_flags

    assert xla_flags(current, version) == expect


def test_the_flags_are_in_effect_in_this_process():
    import jaxlib.version

    from vpcalib.core.compile_options import CPU_FLAGS, MEASURED_JAXLIB

    if os.environ.get("VPCALIB_XLA_DEFAULTS") == "0":
        pytest.skip("VPCALIB_XLA_DEFAULTS=0 turns them off")
    if tuple(int(v) for v in jaxlib.version.__version__.split(".")[:2]) != MEASURED_JAXLIB:
        pytest.skip("the flags are set only on the jaxlib they were measured on")
    for k in CPU_FLAGS:
        assert k in os.environ.get("XLA_FLAGS", "")


def test_a_program_that_cannot_be_exported_is_called_plainly(tmp_path):
    @jax.jit
    def h(x):
        y = jax.pure_callback(lambda v: np.asarray(v) * 2.0, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return y + 1.0

    before = aot.stats()["fallback"]
    x = jnp.arange(3.0)
    got = aot.call(h, x, cache_dir=str(tmp_path))
    assert np.array_equal(np.asarray(got), np.asarray(x) * 2.0 + 1.0)
    assert aot.stats()["fallback"] == before + 1


def test_only_the_newest_programs_are_kept(tmp_path):
    folder = tmp_path / "vpcalib-programs"
    folder.mkdir()
    for k in range(5):
        (folder / f"{k}.jaxexport").write_bytes(b"x")
        os.utime(folder / f"{k}.jaxexport", (1000 + k, 1000 + k))
    aot._prune(str(folder), keep=2)
    assert sorted(p.name for p in folder.iterdir()) == ["3.jaxexport", "4.jaxexport"]


def test_inside_another_trace_it_is_the_plain_call(tmp_path):
    # a program called from inside a jitted function is part of that program:
    # nothing is exported for it (its leaves are tracers, not arrays)
    aot.clear()
    outer = jax.jit(lambda p, s: aot.call(_f, p, s, cache_dir=str(tmp_path), power=2)["y"] + 1.0)
    got = outer(*_args())
    assert not list(tmp_path.rglob("*.jaxexport"))
    assert np.array_equal(np.asarray(got), np.asarray(_f(*_args(), power=2)["y"] + 1.0))
