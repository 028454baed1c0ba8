"""Several `vpcalib table` processes at once on one empty compile cache (issue 20).

Users run commands side by side and a study runs workers on one cache folder:
none may crash, read a half-written file (JAX's compile cache, the exported
program, the compiled executable of :mod:`vpcalib.core.aot`) or differ in its
output, and a later process must be served from what they published.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_ARGS = ["-m", "vpcalib", "table", "--select", "C,G,Am", "--quiet"]


def _env(cache):
    env = dict(os.environ, PYTHONPATH=str(ROOT), VPCALIB_JAX_CACHE=str(cache), JAX_LOG_COMPILES="1")
    env.pop("VPCALIB_DEBUG", None)
    return env


@pytest.mark.slow
def test_table_processes_at_once_on_one_empty_cache(tmp_path):
    cache = tmp_path / "cache"
    outs = [tmp_path / f"t{k}.json" for k in range(3)]
    procs = [subprocess.Popen([sys.executable, *_ARGS, "--out", str(o)], env=_env(cache), cwd=str(tmp_path),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for o in outs]
    results = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err[-3000:]
        assert "Error reading persistent compilation cache" not in err, err[-3000:]
    tables = [json.loads(o.read_text()) for o in outs]
    assert tables[1]["positions"] == tables[0]["positions"] == tables[2]["positions"]
    programs = cache / "vpcalib-programs"
    assert len(list(programs.glob("*.jaxexport"))) == 1
    assert len(list(programs.glob("*.xlaexe"))) == 1
    left = [p.name for p in cache.rglob("*") if p.name.startswith(".") and p.name.endswith(".tmp")]
    assert not left and not list(programs.glob(".tmp-*")), left
    # a later process is served from the published executable: nothing traced or compiled
    out = tmp_path / "t3.json"
    r = subprocess.run([sys.executable, *_ARGS, "--out", str(out)], env=_env(cache), cwd=str(tmp_path),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Finished tracing" not in r.stderr and "Finished XLA compilation" not in r.stderr, r.stderr[-3000:]
    assert json.loads(out.read_text())["positions"] == tables[0]["positions"]
