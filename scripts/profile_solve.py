"""Where the batched solve's time goes: the cost of each piece of one step.

Times, per chord, each piece of a solver step on N random chords at their IK
start, each as its own jitted vmap (best of 5): the energy, its gradient, the
Gauss-Newton linearisation (``jax.jacfwd`` of the residuals with JᵀJ, and
``energy.energy_gauss_newton`` through the kinematic chain), the exact
Hessian (``energy.energy_hessian``, and E, ∇E, ∇²E through the kinematic
chain), the masked damped
solves (Cholesky once and with one re-solve, LU), the start and the finish,
and the dispatch of an empty jitted call. docs/speed.md multiplies them by
the step counts. With ``--phases``, instead, the whole ``solve.EXACT_NEWTON``
against truncated copies of it (process CPU ms a chord, best of 4): the
fixed part (IK start, no Gauss-Newton step, one Newton step, the finish;
whole batch), the same with one Gauss-Newton step and the gathered Newton
levels, the Gauss-Newton start and one Newton step, and the whole solve;
the differences are each phase's cost.

    python scripts/profile_solve.py [--n 256] [--phases]
"""
from __future__ import annotations

import argparse
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--phases", action="store_true", help="time EXACT_NEWTON's phases instead")
    cli = ap.parse_args()
    n_arg = cli.n

    from vpcalib.core import lm
    from vpcalib.core._jax import jax, jnp
    from vpcalib.core.chords import analyse, random_positions, stack_targets
    from vpcalib.core.energy import (
        Args,
        energy,
        energy_gauss_newton,
        energy_hessian,
        energy_value_grad_hessian_chain,
        residuals,
    )
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.core.params import paper
    from vpcalib.core.solve import EXACT_NEWTON, _finish, box_bounds, initial_guess, minimize_batch

    neck, hand, p = NeckGeometry(), hand_from_length(), paper()
    ts = [a.targets for a in (analyse(c, neck) for c in random_positions(n_arg, seed=0)) if a.targets is not None]
    T = stack_targets(ts)
    n = len(ts)
    if cli.phases:
        return _phases(p, T, hand, n, EXACT_NEWTON, minimize_batch)
    Y = jax.jit(jax.vmap(lambda t: initial_guess(p, t, hand)))(T)
    lo, hi = box_bounds()
    A = lambda t: Args(p, t, hand)  # noqa: E731

    def jacfwd_lin(y, t):
        jac, r = jax.jacfwd(lambda yy: (residuals(yy, A(t)),) * 2, has_aux=True)(y)
        return jac.T @ r, jac.T @ jac

    G, H = jax.jit(jax.vmap(jacfwd_lin))(Y, T)

    def solve(method, passes):
        def f(y, g, h):
            s = lm.dense_solver(h, g, lm.marquardt_diag(jnp.diag(h), 1e-3), method)
            return lm.projected_step(s, y, g, lo, hi, passes)[0]
        return f

    pieces = {
        "energy E": (lambda y, t: energy(y, A(t)), (Y, T)),
        "E and gradient": (lambda y, t: jax.value_and_grad(energy)(y, A(t)), (Y, T)),
        "Gauss-Newton: jacfwd, JᵀJ": (jacfwd_lin, (Y, T)),
        "Gauss-Newton: chain": (lambda y, t: energy_gauss_newton(y, A(t)), (Y, T)),
        "exact Hessian (energy_hessian)": (lambda y, t: energy_hessian(y, A(t)), (Y, T)),
        "E, grad, Hessian (chain)": (lambda y, t: energy_value_grad_hessian_chain(y, A(t)), (Y, T)),
        "Cholesky solve": (solve("cholesky", 0), (Y, G, H)),
        "Cholesky solve + re-solve": (solve("cholesky", 1), (Y, G, H)),
        "LU solve": (solve("lu", 0), (Y, G, H)),
        "initial guess (IK)": (lambda t: initial_guess(p, t, hand), (T,)),
        "finish (landmarks, terms)": (lambda y, t: _finish(y, 0, True, 0.0, A(t)), (Y, T)),
    }
    print(f"{n} chords, µs per chord (best of 5, each piece its own jitted vmap)")
    for name, (f, a) in pieces.items():
        jf = jax.jit(jax.vmap(f))
        jax.block_until_ready(jf(*a))
        best = min(_once(jf, a) for _ in range(5))
        print(f"  {name:32s} {1e6 * best / n:8.2f}")
    empty = jax.jit(lambda y: y)
    jax.block_until_ready(empty(Y))
    print(f"  {'dispatch of a jitted call':32s} {1e6 * min(_once(empty, (Y,)) for _ in range(20)):8.2f} µs per call")


def _phases(p, targets, hand, n, solver, minimize_batch):
    import dataclasses

    import numpy as np

    from vpcalib.core._jax import jax

    g = solver.gn_steps
    variants = {
        "IK + 1 Newton step + finish (whole batch)": dataclasses.replace(solver, gn_steps=0, max_steps=1,
                                                                         shrink=(1,)),
        "IK + 1 GN step + 1 Newton step + finish": dataclasses.replace(solver, gn_steps=1, max_steps=2),
        f"IK + {g} GN steps + 1 Newton step + finish": dataclasses.replace(solver, max_steps=g + 1),
        "whole EXACT_NEWTON": solver,
    }
    print(f"{n} chords, process CPU ms per chord (best of 4; compile excluded), EXACT_NEWTON truncated")
    for name, s in variants.items():
        f = lambda s=s: jax.block_until_ready(minimize_batch(p, targets, hand, s))  # noqa: E731
        sol = f()
        best = np.inf
        for _ in range(4):
            c0 = time.process_time()
            f()
            best = min(best, time.process_time() - c0)
        print(f"  {name:44s} {1e3 * best / n:7.3f}   converged {100 * np.mean(sol.converged):5.1f} %")


def _once(f, a):
    from vpcalib.core._jax import jax

    t0 = time.perf_counter()
    jax.block_until_ready(f(*a))
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
