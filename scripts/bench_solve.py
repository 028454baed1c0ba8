"""Benchmark the energy minimiser against scipy and jaxopt, in one run.

Solves N random chords (vpcalib.core.chords.random_positions) and prints per-chord
times of: vpcalib's batched Levenberg-Marquardt; scipy.optimize L-BFGS-B with
numerical (2-point) gradients, one chord at a time; jaxopt LBFGSB under vmap;
the ratios; and the energies each reaches (relative to the best of the three).
Then the whole-process wall time of `vpcalib table` on the built-in library,
cold (no compilation cache) and with the persistent compilation cache warm.

    python scripts/bench_solve.py [--n 256] [--n-scipy 8]
"""
from __future__ import annotations

import argparse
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
    args = ap.parse_args()

    from scipy.optimize import minimize as scipy_minimize

    from vpcalib.core._jax import jax, jnp
    from vpcalib.core._jaxopt import jaxopt
    from vpcalib.core.chords import analyse, random_positions, stack_targets
    from vpcalib.core.energy import Args, energy
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.core.params import paper
    from vpcalib.core.solve import LevenbergMarquardt, box_bounds, initial_guess, minimize_batch

    neck, hand, p = NeckGeometry(), hand_from_length(), paper()
    ans = [analyse(c, neck) for c in random_positions(args.n, seed=0)]
    ts = [a.targets for a in ans if a.targets is not None]
    T = stack_targets(ts)
    n = len(ts)
    solver = LevenbergMarquardt()

    def timed(f, reps=3):
        out = f()
        jax.block_until_ready(out)  # compile
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            out = f()
            jax.block_until_ready(out)
            best = min(best, time.perf_counter() - t0)
        return out, best

    sol, t_lm = timed(lambda: minimize_batch(p, T, hand, solver))
    e_lm = np.asarray(sol.energy)
    # the exact-Hessian Newton tail (issue 20), same chords, same run
    newton = LevenbergMarquardt(hessian="exact", max_steps=40)
    sol_nt, t_nt = timed(lambda: minimize_batch(p, T, hand, newton))
    e_nt = np.asarray(sol_nt.energy)

    # jaxopt LBFGSB under vmap: same energy, same start, same box.
    lo, hi = box_bounds()

    def lbfgsb_one(t):
        opt = jaxopt.LBFGSB(fun=lambda y: energy(y, Args(p, t, hand)), maxiter=500, tol=1e-9)
        return opt.run(initial_guess(p, t, hand), bounds=(lo, hi)).params

    lbfgsb = jax.jit(jax.vmap(lbfgsb_one))
    y_jo, t_jo = timed(lambda: lbfgsb(T), reps=1)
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

    per = lambda t, m: 1e3 * t / m  # noqa: E731  ms per chord
    best = np.minimum(e_lm, e_jo)
    print(f"random chords: {n} (scipy on the first {ns})")
    print(f"  vpcalib LM, batched   : {per(t_lm, n):8.3f} ms/chord")
    print(f"  vpcalib exact Newton  : {per(t_nt, n):8.3f} ms/chord   ratio {t_nt / t_lm:7.2f}x"
          f"   (hessian='exact', max_steps=40)")
    print(f"  jaxopt LBFGSB, vmap   : {per(t_jo, n):8.3f} ms/chord   ratio {t_jo / t_lm:7.1f}x")
    print(f"  scipy L-BFGS-B, num.g : {per(t_sp, ns):8.3f} ms/chord   ratio {per(t_sp, ns) / per(t_lm, n):7.1f}x")
    rel = lambda e, b: (e - b) / np.abs(b)  # noqa: E731
    b_s = np.minimum(np.minimum(e_lm[:ns], e_jo[:ns]), e_sp)
    print("energy reached, relative to the best of the three (median / max):")
    print(f"  vpcalib LM  : {np.median(rel(e_lm[:ns], b_s)):9.2e} / {np.max(rel(e_lm[:ns], b_s)):9.2e}"
          f"   (all {n}: vs jaxopt median {np.median(rel(e_lm, best)):9.2e})")
    print(f"  jaxopt      : {np.median(rel(e_jo[:ns], b_s)):9.2e} / {np.max(rel(e_jo[:ns], b_s)):9.2e}")
    print(f"  scipy       : {np.median(rel(e_sp, b_s)):9.2e} / {np.max(rel(e_sp, b_s)):9.2e}")
    print(f"  LM converged: {np.mean(np.asarray(sol.converged)):.2f}, median steps "
          f"{np.median(np.asarray(sol.n_steps)):.0f}")
    b_nt = np.minimum(e_lm, e_nt)
    print(f"  exact Newton: converged {np.mean(np.asarray(sol_nt.converged)):.2f}, median steps "
          f"{np.median(np.asarray(sol_nt.n_steps)):.0f} (max {np.max(np.asarray(sol_nt.n_steps))}); "
          f"energy vs default LM, relative to the lower of the two, max: Newton "
          f"{np.max(rel(e_nt, b_nt)):9.2e}, default {np.max(rel(e_lm, b_nt)):9.2e}")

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


if __name__ == "__main__":
    main()
