"""vpcalib.core.aot: exported programs reused across processes, never stale."""
import os
import subprocess
import sys
import time
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from vpcalib.core import aot
from vpcalib.core._jax import jax, jnp

ROOT = Path(__file__).resolve().parent.parent
_traced = []
# In _f's program, so that no earlier session's entry in JAX's compile cache matches it:
# whether aot writes an executable depends on whether JAX's cache served the compilation.
_SALT = time.time_ns() % 2**62


@pytest.fixture(autouse=True)
def _no_compile_cache_entries():
    # and none of this session's programs goes into JAX's cache (restored after)
    old = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    yield
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old)


class Pair(NamedTuple):
    x: jax.Array
    w: jax.Array


@partial(jax.jit, static_argnames=("power",))
def _f(p: Pair, s, power: int = 2):
    _traced.append(power)  # runs only while tracing
    return {"y": jnp.sum(p.w * p.x ** power) * s, "z": jnp.cumsum(p.x), "salt": jnp.asarray(_SALT)}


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
    # the compiled executable is loaded: neither the export nor JAX's cache is read
    assert aot.stats()["exe_loaded"] == before["exe_loaded"] + 1
    assert aot.stats()["loaded"] == before["loaded"]
    assert aot.stats()["exported"] == before["exported"]
    assert _equal(again, direct)
    # without the executable the export serves, and the executable is written again
    for exe in (tmp_path / "vpcalib-programs").glob("*.xlaexe"):
        exe.unlink()
    aot.clear()
    jax.clear_caches()
    before = aot.stats()
    third = aot.call(_f, *_args(), cache_dir=str(tmp_path), power=3)
    assert len(_traced) == n
    assert aot.stats()["loaded"] == before["loaded"] + 1
    assert aot.stats()["exe_written"] == before["exe_written"] + 1
    assert _equal(third, direct)


def test_other_shapes_and_static_arguments_are_other_programs(tmp_path):
    aot.clear()
    aot.call(_f, *_args(5), cache_dir=str(tmp_path), power=2)
    aot.call(_f, *_args(7), cache_dir=str(tmp_path), power=2)
    r = aot.call(_f, *_args(5), cache_dir=str(tmp_path), power=4)
    assert len(list((tmp_path / "vpcalib-programs").glob("*.jaxexport"))) == 3
    assert len(list((tmp_path / "vpcalib-programs").glob("*.xlaexe"))) == 3
    assert _equal(r, _f(*_args(5), power=4))


def test_a_damaged_file_is_traced_afresh(tmp_path):
    aot.clear()
    aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    (path,) = (tmp_path / "vpcalib-programs").glob("*.jaxexport")
    path.write_bytes(path.read_bytes()[:50])
    for exe in (tmp_path / "vpcalib-programs").glob("*.xlaexe"):
        exe.unlink()  # else the executable serves without the export
    aot.clear()
    jax.clear_caches()
    n = len(_traced)
    got = aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    assert len(_traced) == n + 1
    assert _equal(got, _f(*_args(), power=2))
    assert path.stat().st_size > 50  # rewritten whole


@pytest.mark.parametrize("damage", [lambda b: b[:50], lambda b: b[:len(b) // 2], lambda b: b"\0" * len(b),
                                    lambda b: b""])
def test_a_damaged_executable_falls_back_and_is_written_whole_again(tmp_path, damage):
    aot.clear()
    direct = _f(*_args(), power=2)
    aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    (exe,) = (tmp_path / "vpcalib-programs").glob("*.xlaexe")
    whole = exe.read_bytes()
    exe.write_bytes(damage(whole))
    aot.clear()
    jax.clear_caches()
    before = aot.stats()
    got = aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    assert _equal(got, direct)
    assert aot.stats()["exe_loaded"] == before["exe_loaded"]
    assert aot.stats()["loaded"] == before["loaded"] + 1  # served from the export
    assert aot.stats()["exe_written"] == before["exe_written"] + 1
    got_exe = aot._read_exe(str(exe))  # rewritten whole: it loads and computes the same
    assert got_exe is not None
    compiled, out_tree = got_exe
    leaves = jax.tree_util.tree_leaves(_args())
    assert _equal(jax.tree_util.tree_unflatten(out_tree, compiled(*leaves)), direct)
    assert not list((tmp_path / "vpcalib-programs").glob(".tmp-*"))


def test_the_executable_key_follows_what_selects_the_code(monkeypatch):
    k = aot.executable_key("abc")
    assert aot.executable_key("abc") == k
    assert aot.executable_key("abd") != k
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_fast_math=false")
    assert aot.executable_key("abc") != k
    monkeypatch.undo()
    monkeypatch.setattr(aot, "host_cpu", lambda: "another cpu")
    assert aot.executable_key("abc") != k
    monkeypatch.undo()
    assert aot.executable_key("abc") == k
    assert aot.host_cpu().strip()


def test_loaded_executables_are_released_with_jax_caches(tmp_path):
    # jit_memory releases memory mappings by jax.clear_caches(): our executables must go too
    aot.clear()
    aot.call(_f, *_args(), cache_dir=str(tmp_path), power=2)
    assert len(aot._memo) >= 1
    jax.clear_caches()
    assert len(aot._memo) == 0


def test_the_compile_cache_publishes_whole_entries(tmp_path):
    from jax._src.lru_cache import LRUCache

    from vpcalib.core._jax import atomic_cache_installed

    assert atomic_cache_installed()
    cache = LRUCache(str(tmp_path), max_size=-1)
    cache.put("k1", b"first" * 1000)
    cache.put("k1", b"second")  # the first writer's entry stays, as in JAX
    assert cache.get("k1") == b"first" * 1000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k1-cache"]  # no temporary left
    umask = os.umask(0o022)
    os.umask(umask)
    assert (tmp_path / "k1-cache").stat().st_mode & 0o777 == 0o666 & ~umask  # as JAX's write_bytes
    with pytest.raises(ValueError):
        cache.put("", b"x")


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


_CHILD_HIT = """
import sys
import numpy as np
from vpcalib.core import aot
from vpcalib.core._jax import jax, jnp
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every program into JAX's cache
@jax.jit
def g(x):
    return jnp.cumsum(jnp.cos(x) * x) + jnp.concatenate([x[1:], x[:1]])
x = jnp.linspace(0.0, 1.0, 11)
r = aot.call(g, x, cache_dir=sys.argv[1])
assert np.array_equal(np.asarray(r), np.asarray(g(x))), "differs"
print("OK", aot.stats())
"""


def test_an_executable_from_the_compile_cache_is_not_written_again(tmp_path):
    # an executable JAX's cache loaded cannot be serialised whole (jaxlib 0.10: it fails
    # at run time): after a JAX-cache hit no executable file may be written
    env = dict(os.environ, PYTHONPATH=str(ROOT), VPCALIB_JAX_CACHE=str(tmp_path))

    def child():
        r = subprocess.run([sys.executable, "-c", _CHILD_HIT, str(tmp_path)], env=env, cwd=str(ROOT),
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout

    assert "'exe_written': 1" in child()  # compiled here: kept
    for exe in (tmp_path / "vpcalib-programs").glob("*.xlaexe"):
        exe.unlink()
    out = child()  # the export, then JAX's cache: nothing written
    assert "'loaded': 1" in out and "'exe_written': 0" in out
    assert not list((tmp_path / "vpcalib-programs").glob("*.xlaexe"))
    assert "'loaded': 1" in child()  # and it still runs from there


def test_processes_at_once_on_one_empty_folder(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), VPCALIB_JAX_CACHE=str(tmp_path))
    procs = [subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path)], env=env, cwd=str(ROOT),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
        assert out.startswith("OK")
    assert len(list((tmp_path / "vpcalib-programs").glob("*.jaxexport"))) == 1
    assert len(list((tmp_path / "vpcalib-programs").glob("*.xlaexe"))) == 1
    assert not list((tmp_path / "vpcalib-programs").glob(".tmp-*"))
    # a later process loads what they published
    out = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path)], env=env, cwd=str(ROOT),
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "'exe_loaded': 1" in out.stdout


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
