"""Compilation cost where a user waits: each jitted program's compile time, cold.

Each workload runs in a fresh process twice: first with an empty compile
cache (cold: what a new machine sees), then with the cache the first run
filled (warm: a user's second start). JAX's own compile log
(``JAX_LOG_COMPILES=1``) gives every program's tracing, lowering and XLA
compile time; the process's wall time is measured around it.

    python scripts/bench_compile.py                    # all workloads
    python scripts/bench_compile.py --only table --top 5

Numbers depend on the machine and on what else runs on it: compare runs
made one after the other on the same machine, and read the ratios.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: Workloads: a name and the Python code a fresh process runs.
WORKLOADS = {
    # the README's light command, as a user runs it
    "table": "import sys; from vpcalib.cli.main import main; "
             "sys.exit(main(['table', '--chords', 'builtin', '--params', 'paper', '--out', '{tmp}/t.json']))",
    # a small calibration, then the sampler's log-posterior and its gradient
    # (the programs `vpcalib sample` compiles before its first step)
    "posterior": (
        "import numpy as np\n"
        "from vpcalib.core.player import default_player\n"
        "from vpcalib.posterior.synthetic import synthetic_calibration\n"
        "from vpcalib.posterior.batched import batched_log_posterior\n"
        "from vpcalib.posterior.run import initial_walkers\n"
        "res = synthetic_calibration(default_player(), ['C', 'G', 'Am', 'E'], seed=1).fit\n"
        "p = res.problem\n"
        "th = initial_walkers(res.theta, res.cov, p.lower, p.upper, 8, seed=0)\n"
        "f = batched_log_posterior(p, chunk=8)\n"
        "f(th); f.value_and_grad(th)\n"),
}

#: JAX's compile log lines (jax/_src/pjit.py, interpreters/pxla.py)
_LINES = (("tracing", re.compile(r"Finished tracing (?P<name>.+?) for jit in (?P<s>[0-9.eE+-]+) sec")),
          ("jaxpr", re.compile(r"Finished jaxpr to MLIR module conversion (?P<name>.+?) in (?P<s>[0-9.eE+-]+) sec")),
          ("XLA", re.compile(r"Finished XLA compilation of (?P<name>.+?) in (?P<s>[0-9.eE+-]+) sec")))


def run_once(code: str, cache: str, tmp: str) -> tuple[float, list, int]:
    """(wall s, [(stage, program, s)], exit code) of one fresh process."""
    env = dict(os.environ, VPCALIB_JAX_CACHE=cache, JAX_LOG_COMPILES="1", PYTHONPATH=str(ROOT),
               MPLBACKEND="Agg")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code.replace("{tmp}", tmp)], env=env, capture_output=True,
                       text=True)
    wall = time.perf_counter() - t0
    events = []
    for line in (r.stderr + r.stdout).splitlines():
        for stage, pat in _LINES:
            m = pat.search(line)
            if m:
                events.append((stage, m.group("name"), float(m.group("s"))))
    if r.returncode != 0:
        sys.stderr.write(r.stderr[-2000:])
    return wall, events, r.returncode


def summarise(events: list) -> dict:
    by = {}
    for stage, name, s in events:
        d = by.setdefault(name, {"tracing": 0.0, "jaxpr": 0.0, "XLA": 0.0, "n": 0})
        d[stage] += s
        d["n"] += stage == "XLA"
    return by


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(WORKLOADS), action="append", help="run only these workloads")
    ap.add_argument("--top", type=int, default=8, help="programs listed per workload (slowest first)")
    args = ap.parse_args()
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores")
    for name in args.only or list(WORKLOADS):
        with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as tmp:
            cold, ev, rc = run_once(WORKLOADS[name], cache, tmp)
            warm, ev_w, rc_w = run_once(WORKLOADS[name], cache, tmp)
        by = summarise(ev)
        xla = sum(d["XLA"] for d in by.values())
        lower = sum(d["tracing"] + d["jaxpr"] for d in by.values())
        xla_w = sum(s for st, _, s in ev_w if st == "XLA")
        print(f"\n== {name}: exit {rc}/{rc_w}; whole process cold {cold:.1f} s, warm {warm:.1f} s "
              f"(warm/cold {warm / cold:.2f})")
        print(f"   cold: {sum(d['n'] for d in by.values())} XLA compilations, {xla:.1f} s XLA + "
              f"{lower:.1f} s tracing/lowering; warm: {xla_w:.1f} s XLA (cache hits are not logged)")
        print(f"   {'program':60s} {'XLA s':>7s} {'trace+lower s':>13s} {'n':>3s}")
        for prog, d in sorted(by.items(), key=lambda kv: -kv[1]["XLA"])[:args.top]:
            print(f"   {prog[:60]:60s} {d['XLA']:7.2f} {d['tracing'] + d['jaxpr']:13.2f} {d['n']:3d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
