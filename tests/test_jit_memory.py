"""Issue 25: XLA:CPU at the kernel's limit on memory mappings (vpcalib.core.jit_memory).

The suite crashed on a fresh machine (segmentation fault in the compile cache's
write, ~190 tests into one process) because every compiled kernel holds ~3
memory mappings while JAX keeps it, and XLA:CPU dies when the process reaches
``vm.max_map_count``. Each test here runs in a subprocess, so a crash fails
the test instead of killing pytest:

* the crash's conditions, reproduced: a process whose mappings sit just below
  the limit dies by a signal when XLA compiles, unless vpcalib is there to
  refuse with one line;
* the guard: with a low release threshold, compiled programs are released
  again and again, the mapping count stays bounded and the results are the
  same bit for bit.
"""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vpcalib.core.jit_memory import map_limit

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(map_limit() is None, reason="no vm.max_map_count on this system")

# Takes mappings up to FRACTION of the limit with 1-page anonymous maps of
# alternating protection (so the kernel cannot merge them), then solves a
# table. The fill happens before vpcalib is imported when GUARD is 0.
FILL = textwrap.dedent("""
    import mmap, sys
    fraction, guard = float(sys.argv[1]), sys.argv[2] == "1"
    limit = int(open("/proc/sys/vm/max_map_count").read())
    def maps():
        return open("/proc/self/maps", "rb").read().count(b"\\n")
    if not guard:
        import os
        os.environ["VPCALIB_MAP_RELEASE_FRACTION"] = "10"     # the guard never acts
    from vpcalib.cli.main import main
    from vpcalib.core._jax import jax
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # write every program
    keep, prot = [], (mmap.PROT_READ, mmap.PROT_READ | mmap.PROT_WRITE)
    for i in range(max(0, int(fraction * limit) - maps())):
        keep.append(mmap.mmap(-1, 4096, prot=prot[i % 2]))
    print("filled", maps(), "of", limit, flush=True)
    sys.exit(main(["table", "--chords", "builtin", "--select", "C,G,Am", "--params", "paper",
                   "--out", sys.argv[3], "--quiet"]))
""")


def _run(tmp_path, fraction, guard, extra_env=None):
    env = dict(os.environ, **(extra_env or {}))
    env["VPCALIB_JAX_CACHE"] = str(tmp_path / "cache")        # empty: compile and write, as on a new machine
    return subprocess.run([sys.executable, "-c", FILL, str(fraction), "1" if guard else "0",
                           str(tmp_path / "t.json")], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)


def test_near_the_limit_xla_crashes_without_the_guard(tmp_path):
    # the crash's conditions: a few hundred mappings left, one table solve needs ~800
    limit = map_limit()
    r = _run(tmp_path, 1 - 250 / limit, guard=False)
    assert "filled" in r.stdout
    assert r.returncode < 0 or r.returncode >= 128, (r.returncode, r.stderr[-1000:])
    assert not (tmp_path / "t.json").exists()


def test_near_the_limit_vpcalib_refuses_with_one_line(tmp_path):
    r = _run(tmp_path, 0.9, guard=True)
    assert "filled" in r.stdout
    assert r.returncode == 1, (r.returncode, r.stderr[-1000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "vm.max_map_count" in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "t.json").exists()


RELEASE = textwrap.dedent("""
    import json, sys
    import numpy as np
    from vpcalib.core import jit_memory
    from vpcalib.core.chords import BUILTIN_PATH, load_library
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table
    lib = load_library(BUILTIN_PATH)
    rows = []
    for k in (3, 9, 3, 9):                 # two bucket sizes, each compiled, released, needed again
        t = build_table(lib[:k], paper())
        rows.append([p["a"] for p in t["positions"]])
    print(json.dumps({"stats": jit_memory.stats(), "limit": jit_memory.map_limit(), "rows": rows}))
""")


def test_compiled_programs_are_released_and_results_unchanged(tmp_path):
    env = dict(os.environ, VPCALIB_JAX_CACHE=str(tmp_path / "cache"), VPCALIB_MAP_RELEASE_FRACTION="0.004")
    r = subprocess.run([sys.executable, "-c", RELEASE], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    s, limit = out["stats"], out["limit"]
    assert s["releases"] >= 2                                 # programs were dropped while in use
    assert s["last"] < 0.004 * limit + 3000                    # and the count came back down
    rows = out["rows"]
    assert rows[0] == rows[2] and rows[1] == rows[3]           # recompiled / reloaded: same bits
    assert rows[1][:3] == rows[0]                              # and independent of the batch
