"""Compilation cost where a user waits: each jitted program's compile time, cold.

Each workload runs in a fresh process twice: first with an empty compile
cache (cold: what a new machine sees), then with the cache the first run
filled (warm: a user's second start). JAX's own compile log
(``JAX_LOG_COMPILES=1``) gives every program's tracing, lowering and XLA
compile time; the process's wall time is measured around it.

    python scripts/bench_compile.py                    # all workloads
    python scripts/bench_compile.py --only table --top 5 --ref 9b39baf   # a commit, then this tree
    python scripts/bench_compile.py --programs --ref 9b39baf   # per program, this tree vs a commit
    python scripts/bench_compile.py --options                  # per program, under each XLA option set
    python scripts/bench_compile.py --only demo --cold-only --ref 69db8dd   # the reduced demo, cold
    python scripts/bench_compile.py --only table --repeat 5 --ref 3074c05   # medians of 5 cold + warm pairs
    python scripts/bench_compile.py --only table --repeat 5 --path-first /tmp/mld06   # packages from there first

``--programs`` measures the core's big programs one by one instead (size of
the traced program in equations, counting sub-programs; StableHLO lines;
lowering and XLA compile seconds with the cache off: wall time, and the
process's CPU time, which other jobs on the machine disturb much less), each
in a fresh process; with ``--ref`` the same for the ``vpcalib`` package of a git commit
(extracted to a temporary folder), interleaved, so both see the same load.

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
    # (through the CLI's process entry point where the tree has one: its exit is part of the cost)
    "table": "import importlib, sys; m = importlib.import_module('vpcalib.cli.main'); "
             "argv = ['table', '--chords', 'builtin', '--params', 'paper', '--out', '{tmp}/t.json']; "
             "m.entry(argv) if hasattr(m, 'entry') else sys.exit(m.main(argv))",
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
    # the whole reduced demo (photos -> measure -> calibrate -> sample -> table -> animate -> report),
    # a few sampler steps: compilation is what it waits for
    "demo": "import sys; from vpcalib.cli.main import main; "
            "sys.exit(main(['demo', '--small', '--steps', '4', '--out', '{tmp}/demo']))",
    # the full demo as scripts/demo.sh runs it (`vpcalib demo --out demo_out`)
    "demo-full": "import sys; from vpcalib.cli.main import main; "
                 "sys.exit(main(['demo', '--out', '{tmp}/demo']))",
}

#: A demo stage's start line (vpcalib/demo/pipeline.py prints it to stderr,
#: where JAX's compile log goes too, so the order attributes each compilation).
_STAGE = re.compile(r"^\[\d+/\d+\] (?P<stage>\w+) \.\.\.$")

#: Programs of ``--programs``: name -> code that defines ``fn`` and ``args``
#: (a jitted function and its arguments); shapes as the stages use them.
_SETUP = (
    "from vpcalib.core.chords import analyse, load_library, stack_targets\n"
    "from vpcalib.core.neck import NeckGeometry\n"
    "from vpcalib.core.params import paper\n"
    "from vpcalib.core.hand import hand_from_length\n"
    "from vpcalib.core.batch import pad_rows\n"
    "from vpcalib.core import solve\n"
    "ok = [a.targets for a in (analyse(p, NeckGeometry()) for p in load_library('builtin')) if a.targets is not None]\n"
    "hand = hand_from_length()\n")
_CAL = (
    "import vpcalib.calibration as cal\n"
    "from vpcalib.core.chords import load_library, select\n"
    "from vpcalib.core.player import default_player\n"
    "from vpcalib.posterior.synthetic import SMALL_SHARING\n"
    "pos = select(load_library('builtin'), ['C', 'G', 'Am', 'E'])\n"
    "meas = cal.synthetic_measurements(default_player(), pos, noise_deg=1.5, seed=1)\n"
    "prob = cal.build_problem(meas, cal.make_config({'sharing': dict(SMALL_SHARING)}))\n")
PROGRAMS = {
    # `vpcalib table` builtin: 49 positions, one bucket of 64
    "solve, table (64 chords)": _SETUP + (
        "fn = lambda p, t, h: solve.minimize_batch(p, t, h, solve.LevenbergMarquardt())\n"
        "args = (paper(), stack_targets(pad_rows(ok, 64)), hand)\n"),
    # calibration and the sampler's fallback: Newton-polished
    "solve, polished (16 chords)": _SETUP + (
        "fn = lambda p, t, h: solve.minimize_batch(p, t, h, solve.POLISHED)\n"
        "args = (paper(), stack_targets(pad_rows(ok[:16], 16)), hand)\n"),
    # the opt-in exact-Hessian Newton
    "solve, exact Hessian (16 chords)": _SETUP + (
        "fn = lambda p, t, h: solve.minimize_batch(p, t, h, solve.LevenbergMarquardt(hessian='exact'))\n"
        "args = (paper(), stack_targets(pad_rows(ok[:16], 16)), hand)\n"),
    # `vpcalib calibrate`: the outer Jacobian through the implicit derivative
    "calibration Jacobian (4 chords)": _CAL + (
        "from vpcalib.calibration.objective import jacobian_at\n"
        "fn = jacobian_at\n"
        "args = (prob.theta_hat, prob.y_warm, prob)\n"),
    # `vpcalib sample`: the density and its gradient for a block of walkers
    "sampler log-posterior+grad (8x4)": _CAL + (
        "from vpcalib.posterior import density\n"
        "th = jax.numpy.tile(prob.theta_hat, (8, 1))\n"
        "anchor = jax.eval_shape(density._anchor, prob.theta_hat, prob.y_warm, prob)\n"
        "fn = density.log_posterior_and_grad_batch\n"
        "args = (th, prob, anchor)\n"),
}

_MEASURE = """
import json, os, time, collections
import jax
{setup}
def count(jaxpr):
    n = 0
    for e in jaxpr.eqns:
        n += 1
        for p in e.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                if hasattr(sub, "jaxpr") and hasattr(sub, "consts"):
                    n += count(sub.jaxpr)
                elif hasattr(sub, "eqns"):
                    n += count(sub)
    return n
eqns = count(jax.make_jaxpr(fn)(*args).jaxpr)
t0 = time.perf_counter(); low = jax.jit(fn).lower(*args); t_low = time.perf_counter() - t0
lines = len(low.as_text().splitlines())
t0, c0 = time.perf_counter(), time.process_time(); comp = low.compile()
t_xla, c_xla = time.perf_counter() - t0, time.process_time() - c0
run_ms = None
if not any(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(args)):
    jax.block_until_ready(comp(*args)); ts = []
    for _ in range(3):
        t0 = time.perf_counter(); jax.block_until_ready(comp(*args)); ts.append(time.perf_counter() - t0)
    run_ms = 1e3 * min(ts)
    import numpy as np
    np.savez(os.environ["BENCH_OUT"], *[np.asarray(x) for x in jax.tree_util.tree_leaves(comp(*args))]) \
        if os.environ.get("BENCH_OUT") else None
print("RESULT", json.dumps(dict(eqns=eqns, hlo_lines=lines, lower_s=t_low, compile_s=t_xla, compile_cpu_s=c_xla,
                                run_ms=run_ms)))
"""


def measure_program(code: str, pythonpath: str, **env_extra) -> dict | None:
    """Size and cold compile time of one program in a fresh process (cache off)."""
    import json

    env = dict(os.environ, VPCALIB_JAX_CACHE="", PYTHONPATH=pythonpath, MPLBACKEND="Agg", **env_extra)
    r = subprocess.run([sys.executable, "-c", _MEASURE.format(setup=code)], env=env, capture_output=True,
                       text=True, cwd=pythonpath)
    for line in r.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    sys.stderr.write(r.stderr[-2000:])
    return None


def programs(ref: str | None, only: list | None = None) -> int:
    """Print each program's size and compile time (this tree, and ``ref``)."""
    trees = [("this tree", str(ROOT))]
    with tempfile.TemporaryDirectory() as old:
        if ref:
            extract(ref, old)
            trees.insert(0, (ref, old))
        print(f"load average {os.getloadavg()[0]:.1f} at start (2 cores: above ~1 means shared)")
        print(f"   {'program':34s} {'tree':10s} {'eqns':>6s} {'HLO lines':>9s} {'lower s':>7s} {'XLA s':>6s} "
              f"{'XLA CPU s':>9s}")
        for name, code in PROGRAMS.items():
            if only and name not in only:
                continue
            for label, path in trees:
                m = measure_program(code, path)
                if m is None:
                    print(f"   {name:34s} {label[:10]:10s} failed")
                    continue
                print(f"   {name:34s} {label[:10]:10s} {m['eqns']:6d} {m['hlo_lines']:9d} "
                      f"{m['lower_s']:7.2f} {m['compile_s']:6.2f} {m['compile_cpu_s']:9.2f}", flush=True)
        print(f"load average {os.getloadavg()[0]:.1f} at end")
    return 0


#: ``--options``: XLA_FLAGS variants (vpcalib's own defaults off, so each is explicit)
OPTIONS = {
    "XLA default": "",
    "fusion emitters off": "--xla_cpu_use_fusion_emitters=false",
    "opt level 0": "--xla_backend_optimization_level=0",
    "no expensive LLVM passes": "--xla_llvm_disable_expensive_passes=true",
}


def options(only: list | None = None) -> int:
    """Per program and XLA option set: compile CPU s, run ms, largest difference from XLA's default."""
    import numpy as np

    print(f"load average {os.getloadavg()[0]:.1f} at start (2 cores: above ~1 means shared)")
    print(f"   {'program':34s} {'options':26s} {'XLA CPU s':>9s} {'run ms':>8s} {'max |diff|':>10s} "
          f"{'max rel diff':>12s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name, code in PROGRAMS.items():
            if only and name not in only:
                continue
            ref = None
            for k, (label, flags) in enumerate(OPTIONS.items()):
                out = os.path.join(tmp, f"{k}.npz")
                m = measure_program(code, str(ROOT), VPCALIB_XLA_DEFAULTS="0", XLA_FLAGS=flags, BENCH_OUT=out)
                if m is None:
                    print(f"   {name:34s} {label:26s} failed")
                    continue
                diff = rel = float("nan")
                if os.path.exists(out):
                    with np.load(out) as z:
                        leaves = [z[f] for f in z.files]
                    if ref is None:
                        ref = leaves
                    pairs = [(a.astype(float), b.astype(float)) for a, b in zip(ref, leaves) if a.size]
                    diff = max(float(np.max(np.abs(a - b))) for a, b in pairs)
                    rel = max(float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300))) if
                              np.any(a != b) else 0.0 for a, b in pairs)
                run = f"{m['run_ms']:8.1f}" if m.get("run_ms") is not None else f"{'-':>8s}"
                print(f"   {name:34s} {label:26s} {m['compile_cpu_s']:9.2f} {run} {diff:10.1e} {rel:12.1e}",
                      flush=True)
    print(f"load average {os.getloadavg()[0]:.1f} at end")
    return 0


#: JAX's compile log lines (jax/_src/pjit.py, interpreters/pxla.py)
_LINES = (("tracing", re.compile(r"Finished tracing (?P<name>.+?) for jit in (?P<s>[0-9.eE+-]+) sec")),
          ("jaxpr", re.compile(r"Finished jaxpr to MLIR module conversion (?P<name>.+?) in (?P<s>[0-9.eE+-]+) sec")),
          ("XLA", re.compile(r"Finished XLA compilation of (?P<name>.+?) in (?P<s>[0-9.eE+-]+) sec")))


#: ``--path-first``: folders put before the tree on PYTHONPATH (e.g. another version of a package)
PATH_FIRST: list = []


def run_once(code: str, cache: str, tmp: str, tree: str = str(ROOT)) -> tuple[float, list, int, float]:
    """(wall s, [(stage, program, s)], exit code, CPU s) of one fresh process on the package in ``tree``."""
    import resource

    env = dict(os.environ, VPCALIB_JAX_CACHE=cache, JAX_LOG_COMPILES="1",
               PYTHONPATH=os.pathsep.join(PATH_FIRST + [tree]), MPLBACKEND="Agg")
    t0 = time.perf_counter()
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    r = subprocess.run([sys.executable, "-c", code.replace("{tmp}", tmp)], env=env, capture_output=True,
                       text=True, cwd=tree)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    events = []
    where = "start"
    for line in (r.stderr + r.stdout).splitlines():
        m = _STAGE.match(line.strip())
        if m:
            where = m.group("stage")
        for stage, pat in _LINES:
            m = pat.search(line)
            if m:
                events.append((stage, m.group("name"), float(m.group("s")), where))
    if r.returncode != 0:
        sys.stderr.write(r.stderr[-2000:])
    if os.environ.get("BENCH_COMPILE_LOG"):   # the child's whole log, to read the small programs
        Path(os.environ["BENCH_COMPILE_LOG"]).write_text(r.stderr)
    return wall, events, r.returncode, cpu


def summarise(events: list) -> dict:
    by = {}
    for stage, name, s, _ in events:
        d = by.setdefault(name, {"tracing": 0.0, "jaxpr": 0.0, "XLA": 0.0, "n": 0})
        d[stage] += s
        d["n"] += stage == "XLA"
    return by


def extract(ref: str, dest: str) -> None:
    """The ``vpcalib`` package as committed at ``ref``, into ``dest`` (git archive | tar)."""
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "vpcalib"], capture_output=True,
                          check=True).stdout
    subprocess.run(["tar", "-x", "-C", dest], input=arch, check=True)


def workload(name: str, label: str, tree: str, top: int, cold_only: bool = False) -> None:
    """Run one workload cold then warm on ``tree`` and print its compile report."""
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as tmp:
        cold, ev, rc, cpu = run_once(WORKLOADS[name], cache, tmp, tree)
        warm, ev_w, rc_w, cpu_w = (run_once(WORKLOADS[name], cache, tmp, tree) if not cold_only
                                   else (float("nan"), [], 0, float("nan")))
    by = summarise(ev)
    xla = sum(d["XLA"] for d in by.values())
    lower = sum(d["tracing"] + d["jaxpr"] for d in by.values())
    xla_w = sum(s for st, _, s, _ in ev_w if st == "XLA")
    n_w = sum(st == "XLA" for st, _, _, _ in ev_w)
    print(f"\n== {name} [{label}]: exit {rc}/{rc_w}; whole process cold {cold:.1f} s, warm {warm:.1f} s "
          f"(warm/cold {warm / cold:.2f}); CPU cold {cpu:.1f} s, warm {cpu_w:.1f} s; "
          f"load average {load:.1f} before, {os.getloadavg()[0]:.1f} after")
    print(f"   cold: {sum(d['n'] for d in by.values())} XLA compilations, {xla:.1f} s XLA + "
          f"{lower:.1f} s tracing/lowering; warm: {n_w} compilations, {xla_w:.1f} s XLA "
          "(cache hits are not logged)")
    stages = {}
    for st, _, sec, where in ev:
        d = stages.setdefault(where, {"XLA": 0.0, "n": 0, "small": 0, "small_s": 0.0, "lower": 0.0})
        if st == "XLA":
            d["XLA"] += sec
            d["n"] += 1
            # below the persistent cache's threshold (0.2 s): compiled again on every start
            d["small"] += sec < 0.2
            d["small_s"] += sec * (sec < 0.2)
        else:
            d["lower"] += sec
    if len(stages) > 1:
        print(f"   {'stage':12s} {'XLA s':>7s} {'n':>4s} {'of which < 0.2 s: n':>20s} {'s':>6s} "
              f"{'trace+lower s':>13s}")
        for where, d in stages.items():
            print(f"   {where:12s} {d['XLA']:7.1f} {d['n']:4d} {d['small']:20d} {d['small_s']:6.1f} "
                  f"{d['lower']:13.1f}")
    print(f"   {'program':60s} {'XLA s':>7s} {'trace+lower s':>13s} {'n':>3s}")
    for prog, d in sorted(by.items(), key=lambda kv: -kv[1]["XLA"])[:top]:
        if d["n"]:
            print(f"   {prog[:60]:60s} {d['XLA']:7.2f} {d['tracing'] + d['jaxpr']:13.2f} {d['n']:3d}")


def repeated(name: str, trees: list, repeat: int) -> None:
    """``repeat`` rounds of (cold, warm) per tree, the trees interleaved in each round; medians."""
    import statistics

    rows = {label: {"cold": [], "warm": [], "cold_cpu": [], "warm_cpu": []} for label, _ in trees}
    loads = [os.getloadavg()[0]]
    for _ in range(repeat):
        for label, tree in trees:
            with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as tmp:
                cold, _, rc, cpu = run_once(WORKLOADS[name], cache, tmp, tree)
                warm, _, rc_w, cpu_w = run_once(WORKLOADS[name], cache, tmp, tree)
            if rc or rc_w:
                print(f"   {label}: exit {rc}/{rc_w}")
            r = rows[label]
            r["cold"].append(cold), r["warm"].append(warm), r["cold_cpu"].append(cpu), r["warm_cpu"].append(cpu_w)
        loads.append(os.getloadavg()[0])
    print(f"\n== {name}: {repeat} rounds (cold = empty compile cache, then warm), medians; "
          f"load average {min(loads):.1f}-{max(loads):.1f} (2 cores: above ~1 means shared)")
    print(f"   {'tree':12s} {'cold wall s':>11s} {'cold CPU s':>10s} {'warm wall s':>11s} {'warm CPU s':>10s}   "
          "CPU s of each round (cold / warm)")
    for label, r in rows.items():
        med = {k: statistics.median(v) for k, v in r.items()}
        each = ", ".join(f"{c:.2f}/{w:.2f}" for c, w in zip(r["cold_cpu"], r["warm_cpu"]))
        print(f"   {label[:12]:12s} {med['cold']:11.2f} {med['cold_cpu']:10.2f} {med['warm']:11.2f} "
              f"{med['warm_cpu']:10.2f}   {each}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(WORKLOADS), action="append", help="run only these workloads")
    ap.add_argument("--top", type=int, default=8, help="programs listed per workload (slowest first)")
    ap.add_argument("--programs", action="store_true",
                    help="per program: size and cold compile time (see the module doc)")
    ap.add_argument("--options", action="store_true",
                    help="per program: compile CPU s and run ms under each XLA option set of OPTIONS")
    ap.add_argument("--cold-only", action="store_true", help="workloads: skip the warm run")
    ap.add_argument("--ref", default=None, help="also measure this git commit's vpcalib (before this tree's)")
    ap.add_argument("--program", action="append", choices=sorted(PROGRAMS),
                    help="with --programs: only these programs")
    ap.add_argument("--repeat", type=int, default=0,
                    help="workloads: this many (cold, warm) rounds per tree, interleaved; print medians")
    ap.add_argument("--path-first", action="append", default=[],
                    help="a folder put before the tree on the child's PYTHONPATH (repeatable)")
    args = ap.parse_args()
    PATH_FIRST.extend(os.path.abspath(p) for p in args.path_first)
    if args.programs:
        return programs(args.ref, args.program)
    if args.options:
        return options(args.program)
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as old:
        trees = [("this tree", str(ROOT))]
        if args.ref:
            extract(args.ref, old)
            trees.insert(0, (args.ref, old))
        for name in args.only or list(WORKLOADS):
            if args.repeat:
                repeated(name, trees, args.repeat)
                continue
            for label, tree in trees:
                workload(name, label, tree, args.top, args.cold_only)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
