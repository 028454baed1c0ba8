"""Benchmark the energy minimiser against scipy and jaxopt, in one run.

Solves N random chords (vpcalib.core.chords.random_positions) and prints, for
vpcalib's default batched Levenberg-Marquardt (Gauss-Newton) and the
exact-Hessian Newton solver (``solve.EXACT_NEWTON``), side by side: ms a
chord (wall, best of 3; and process CPU), % converged, median and max steps,
and the energy each reaches relative to the default's, chord by chord. With
``--ref COMMIT`` also the default solver and EXACT_NEWTON of that commit's
vpcalib (in a subprocess, same chords, same machine, run between this tree's
timings).
Then scipy.optimize L-BFGS-B with numerical (2-point) gradients, one chord at
a time, and jaxopt LBFGSB under vmap, the ratios and their energies; then
the whole-process wall time of `vpcalib table` on the built-in library, cold
(no compilation cache) and with the persistent compilation cache warm. The
solvers' table is printed for the built-in library's chords too; with
``--compile`` also each solver's compile time (cold: the persistent cache off).

    python scripts/bench_solve.py [--n 256] [--n-scipy 8] [--ref 69db8dd] [--no-cli] [--solvers-only] [--compile]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="chords for the batched solvers")
    ap.add_argument("--n-scipy", type=int, default=8, help="chords for scipy (it is slow)")
    ap.add_argument("--no-cli", action="store_true", help="skip the CLI wall-time part")
    ap.add_argument("--solvers-only", action="store_true", help="skip jaxopt, scipy and the CLI")
    ap.add_argument("--ref", default=None, help="also time this git commit's default solver")
    ap.add_argument("--compile", action="store_true", help="also time each solver's compilation, cold")
    args = ap.parse_args()

    from scipy.optimize import minimize as scipy_minimize

    from vpcalib.core._jax import jax, jnp
    from vpcalib.core._jaxopt import jaxopt
    from vpcalib.core.chords import analyse, load_library, random_positions, stack_targets
    from vpcalib.core.energy import Args, energy
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.core.params import paper
    from vpcalib.core.solve import EXACT_NEWTON, LevenbergMarquardt, box_bounds, initial_guess, minimize_batch

    neck, hand, p = NeckGeometry(), hand_from_length(), paper()
    ans = [analyse(c, neck) for c in random_positions(args.n, seed=0)]
    ts = [a.targets for a in ans if a.targets is not None]
    T = stack_targets(ts)
    n = len(ts)
    def timed(f, reps=3):
        out = f()
        jax.block_until_ready(out)  # compile
        best, best_cpu = np.inf, np.inf
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.process_time()
            out = f()
            jax.block_until_ready(out)
            best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
        return out, best, best_cpu

    def compile_time(targets, solver):
        """Wall and process-CPU seconds to compile the solver's program cold
        (the persistent compilation cache off for this compile)."""
        jax.config.update("jax_enable_compilation_cache", False)
        try:
            t0, c0 = time.perf_counter(), time.process_time()
            minimize_batch.lower(p, targets, hand, solver).compile()
            return time.perf_counter() - t0, time.process_time() - c0
        finally:
            jax.config.update("jax_enable_compilation_cache", True)

    solvers = {"default LM (Gauss-Newton)": LevenbergMarquardt(), "EXACT_NEWTON": EXACT_NEWTON}
    builtin = stack_targets([a.targets for a in (analyse(c, neck) for c in load_library("builtin"))
                             if a.targets is not None])
    if args.compile:  # first: a program compiled once is reused from memory
        print(f"compile, cold (no persistent cache), {n} random chords: wall s / process CPU s")
        for name, solver in solvers.items():
            w, c = compile_time(T, solver)
            print(f"  {name:26s} {w:7.2f} / {c:7.2f}", flush=True)
    per = lambda t, m: 1e3 * t / m  # noqa: E731  ms per chord
    rel = lambda e, b: (e - b) / np.abs(b)  # noqa: E731
    for label, targets in ((f"random chords: {n}", T),
                           (f"built-in library: {builtin.press.shape[0]} chords", builtin)):
        m = targets.press.shape[0]
        sols, walls, cpus = {}, {}, {}
        for name, solver in solvers.items():
            sols[name], walls[name], cpus[name] = timed(lambda s=solver, t=targets: minimize_batch(p, t, hand, s))
        ref = _ref_default(args.ref, args.n) if args.ref and targets is T else None
        e_lm = np.asarray(sols["default LM (Gauss-Newton)"].energy)
        if targets is T:
            random_sol, random_wall = sols["default LM (Gauss-Newton)"], walls["default LM (Gauss-Newton)"]
        print(label)
        print("  solver                      ms/chord  CPU ms/chord  converged  steps med/max   "
              "energy vs default LM per chord, relative: median / max")
        rows = [(k, walls[k], cpus[k], np.asarray(v.converged), np.asarray(v.n_steps), np.asarray(v.energy))
                for k, v in sols.items()]
        for name, r in (ref or {}).items():
            label_r = "default LM" if name == "LevenbergMarquardt" else name
            rows.append((f"{label_r} at {args.ref}", r["wall"], r["cpu"], np.asarray(r["converged"]),
                         np.asarray(r["n_steps"]), np.asarray(r["energy"])))
        for k, w, c, conv, steps, e in rows:
            r = rel(e, e_lm)
            print(f"  {k:26s} {per(w, m):9.3f} {per(c, m):12.3f} {100 * np.mean(conv):9.1f} % "
                  f"{np.median(steps):6.0f} / {np.max(steps):3d}   {np.median(r):10.2e} / {np.max(r):9.2e}"
                  f"  (lower on {np.sum(r < -1e-9)}, higher on {np.sum(r > 1e-9)})", flush=True)
    sol, t_lm = random_sol, random_wall
    e_lm = np.asarray(sol.energy)
    if args.solvers_only:
        return

    # jaxopt LBFGSB under vmap: same energy, same start, same box.
    lo, hi = box_bounds()

    def lbfgsb_one(t):
        opt = jaxopt.LBFGSB(fun=lambda y: energy(y, Args(p, t, hand)), maxiter=500, tol=1e-9)
        return opt.run(initial_guess(p, t, hand), bounds=(lo, hi)).params

    lbfgsb = jax.jit(jax.vmap(lbfgsb_one))
    y_jo, t_jo, _ = timed(lambda: lbfgsb(T), reps=1)
    efun = jax.jit(jax.vmap(lambda y, t: energy(y, Args(p, t, hand))))
    e_jo = np.asarray(efun(y_jo, T))

    # scipy L-BFGS-B with numerical gradients, chord by chord.
    ns = min(args.n_scipy, n)
    bounds = [(0.0, 1.0)] * 20 + [(None, None)] * 6
    e_sp, t_sp = [], 0.0
    for k in range(ns):
        t = ts[k]
        f = jax.jit(lambda y, t=t: energy(y, Args(p, t, hand)))
        f(jnp.zeros(26)).block_until_ready()  # compile outside the timing
        y0 = np.asarray(initial_guess(p, t, hand))
        tk = time.perf_counter()
        r = scipy_minimize(lambda y: float(f(y)), y0, method="L-BFGS-B", bounds=bounds,
                           options=dict(maxiter=15000, maxfun=10 ** 6))
        t_sp += time.perf_counter() - tk
        e_sp.append(r.fun)
    e_sp = np.asarray(e_sp)

    best = np.minimum(e_lm, e_jo)
    print(f"scipy on the first {ns} chords")
    print(f"  jaxopt LBFGSB, vmap   : {per(t_jo, n):8.3f} ms/chord   ratio {t_jo / t_lm:7.1f}x")
    print(f"  scipy L-BFGS-B, num.g : {per(t_sp, ns):8.3f} ms/chord   ratio {per(t_sp, ns) / per(t_lm, n):7.1f}x")
    b_s = np.minimum(np.minimum(e_lm[:ns], e_jo[:ns]), e_sp)
    print("energy reached, relative to the best of the three (median / max):")
    print(f"  vpcalib LM  : {np.median(rel(e_lm[:ns], b_s)):9.2e} / {np.max(rel(e_lm[:ns], b_s)):9.2e}"
          f"   (all {n}: vs jaxopt median {np.median(rel(e_lm, best)):9.2e})")
    print(f"  jaxopt      : {np.median(rel(e_jo[:ns], b_s)):9.2e} / {np.max(rel(e_jo[:ns], b_s)):9.2e}")
    print(f"  scipy       : {np.median(rel(e_sp, b_s)):9.2e} / {np.max(rel(e_sp, b_s)):9.2e}")
    if args.no_cli:
        return
    exe = os.path.join(os.path.dirname(sys.executable), "vpcalib")
    out = tempfile.mkdtemp()
    cache = os.path.join(out, "jaxcache")
    env = dict(os.environ, VPCALIB_JAX_CACHE=cache)
    walls = []
    for label in ("cold (empty compilation cache)", "warm compilation cache"):
        t0 = time.perf_counter()
        subprocess.run([exe, "table", "--out", os.path.join(out, "t.json"), "--quiet"], check=True,
                       env=env, stdout=subprocess.DEVNULL)
        walls.append((label, time.perf_counter() - t0))
    for label, w in walls:
        print(f"`vpcalib table` built-in library, {label}: {w:.2f} s wall")
    shutil.rmtree(out, ignore_errors=True)


_REF = """
import json, time, numpy as np
from vpcalib.core._jax import jax
from vpcalib.core import solve
from vpcalib.core.chords import analyse, random_positions, stack_targets
from vpcalib.core.hand import hand_from_length
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import paper
neck, hand, p = NeckGeometry(), hand_from_length(), paper()
ts = [a.targets for a in (analyse(c, neck) for c in random_positions({n}, seed=0)) if a.targets is not None]
T = stack_targets(ts)
out = {{}}
for name in ("LevenbergMarquardt", "EXACT_NEWTON"):
    if not hasattr(solve, name):
        continue
    s = getattr(solve, name)
    s = s() if callable(s) else s
    sol = jax.block_until_ready(solve.minimize_batch(p, T, hand, s))
    wall, cpu = np.inf, np.inf
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(solve.minimize_batch(p, T, hand, s))
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    out[name] = dict(wall=wall, cpu=cpu, energy=np.asarray(sol.energy).tolist(),
                     converged=np.asarray(sol.converged).tolist(), n_steps=np.asarray(sol.n_steps).tolist())
print("RESULT", json.dumps(out))
"""


def _ref_default(ref: str, n: int) -> dict:
    """The default solver and EXACT_NEWTON (where it exists) of vpcalib at git
    commit ``ref`` on the same chords (a subprocess): {name: results}."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as tree:
        arch = subprocess.run(["git", "-C", root, "archive", ref, "vpcalib"], capture_output=True,
                              check=True).stdout
        subprocess.run(["tar", "-x", "-C", tree], input=arch, check=True)
        env = dict(os.environ, PYTHONPATH=tree, VPCALIB_JAX_CACHE="")
        r = subprocess.run([sys.executable, "-c", _REF.format(n=n)], env=env, cwd=tree, capture_output=True,
                           text=True)
    for line in r.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise SystemExit(f"--ref {ref} failed:\n{r.stderr[-2000:]}")


if __name__ == "__main__":
    main()
