"""Diagnostics (not a test): how far a calibration's posterior is from its Laplace approximation.

Given a calibration.json and a chain sampled from it (``vpcalib sample``), prints

1. posterior sd / Laplace sd per parameter (chain's second half);
2. the spread of log(p/q) for independence proposals q: the joint Laplace over
   all parameters, and the conditional Laplace of the "determined" parameters
   with the others held at θ̂ (a small spread means q is close to p there),
   with the share of chords the fast log-posterior had to re-solve;
3. the acceptance of Laplace-move-only chains (``--steps`` steps from the
   chain's last state) for several proposals: the default, scale 1.3 / ν 5,
   Gaussian scale 1.0, and one centred on the chain's own mean and covariance
   (skipped with ``--steps 0``);
4. the slow directions (no evaluations, from the chain alone): per slowest
   parameter its τ, chain sd against the Laplace sd and the HMC metric's sd
   (the warm-up's, stored in the chain file), skewness and 1-99 % range; the
   eigenvalues of the chain's covariance in the metric's whitened
   coordinates (1 everywhere for a perfect linear metric) and the τ of those
   eigen-directions; and a funnel check: the spread of the other parameters
   (metric-whitened) in quartiles of the slowest one;
5. with ``--profile``: the cost of one HMC evaluation (value and gradient of
   all walkers in one call, one process) at the chain's walkers against a
   value alone and against the Laplace start draws, and the share of chords
   the corrector left to Newton and to the full minimiser there (what a
   step's leapfrog evaluations cost, and where).

    .venv/bin/python scripts/diagnose_posterior.py demo_out/calibration.json demo_out/posterior.h5 [--steps 80]
"""
from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("calibration")
    ap.add_argument("chain")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--proposals", type=int, default=280)
    ap.add_argument("--only-slow", action="store_true", help="part 4 only (no density evaluations)")
    ap.add_argument("--profile", action="store_true", help="part 4 and the evaluation profile (part 5) only")
    args = ap.parse_args()

    from vpcalib.calibration.document import calibration_problem, load_calibration
    from vpcalib.core.io import read_json
    from vpcalib.posterior.batched import batched_log_posterior
    from vpcalib.sampling.chain import SamplerSettings, read_chain, run_chain
    from vpcalib.sampling.moves import LaplaceMove, laplace_factor

    calib = load_calibration(args.calibration)
    slow_directions(calib, args.chain)
    if args.profile:
        profile_evaluations(calib, args.chain)
    if args.only_slow or args.profile:
        return
    det = np.array([d["status"] == "determined" for d in read_json(args.calibration, "calibration")
                    ["determinability"]])
    chain, _ = read_chain(args.chain)
    x = chain[chain.shape[0] // 2:].reshape(-1, chain.shape[2])
    mu, cov = calib.theta_hat, calib.cov
    width = calib.upper - calib.lower
    ratio = x.std(0) / np.sqrt(np.diag(cov))
    print(f"[1] posterior sd / Laplace sd over {len(ratio)} parameters: {ratio.min():.2f}-{ratio.max():.2f} "
          f"(median {np.median(ratio):.2f}); {int(det.sum())} determined, {int((~det).sum())} weak or prior")

    W = chain.shape[1]
    problem = calibration_problem(calib)
    lpf = batched_log_posterior(problem, chunk=W // 2)
    rs = np.random.RandomState(0)
    n = args.proposals
    q_all = LaplaceMove(mu, laplace_factor(cov, width=width), scale=1.0, dof=np.inf)
    xa, _ = q_all.get_proposal(np.zeros((n, len(mu))), rs)
    f0 = lpf.n_fallback
    lw = lpf(xa) - q_all.log_density(xa)
    fb_all = (lpf.n_fallback - f0) / (n * problem.n_photos)
    s_dd = (cov[np.ix_(det, det)]
            - cov[np.ix_(det, ~det)] @ np.linalg.solve(cov[np.ix_(~det, ~det)], cov[np.ix_(~det, det)]))
    q_det = LaplaceMove(mu[det], np.linalg.cholesky(s_dd), scale=1.0, dof=np.inf)
    xd, _ = q_det.get_proposal(np.zeros((n, int(det.sum()))), rs)
    xb = np.tile(mu, (n, 1))
    xb[:, det] = xd
    f0 = lpf.n_fallback
    lw_d = lpf(xb) - q_det.log_density(xd)
    fb_det = (lpf.n_fallback - f0) / (n * problem.n_photos)
    print(f"[2] sd of log(p/q): joint Laplace {np.std(lw[np.isfinite(lw)]):.2f} (fallbacks {100 * fb_all:.1f} %); "
          f"determined block, weak at θ̂ {np.std(lw_d[np.isfinite(lw_d)]):.2f} (fallbacks {100 * fb_det:.1f} %)")

    variants = [] if args.steps == 0 else [("default (1 + 0.5/√P, ν 10)", mu, cov, None, 10.0), ("scale 1.3, ν 5", mu, cov, 1.3, 5.0),
                ("Gaussian, scale 1.0", mu, cov, 1.0, np.inf),
                ("pilot: chain mean and covariance", x.mean(0), np.cov(x.T), None, 10.0)]
    for name, m, c, s, nu in variants:
        move = LaplaceMove(m, laplace_factor(c, width=width), scale=s, dof=nu)
        with tempfile.TemporaryDirectory() as d:
            rep = run_chain(lpf, chain[-1], os.path.join(d, "c.h5"),
                            SamplerSettings(max_steps=args.steps, check_every=10 ** 6, progress=False),
                            names=calib.names, moves=[(move, 1.0)])
        print(f"[3] Laplace move only, {name}: acceptance {rep.acceptance:.3f} over {args.steps} steps")


def slow_directions(calib, chain_path, burn: float = 0.2, n_show: int = 5) -> None:
    """Part 4: why the slowest parameters are slow (chain statistics only)."""
    from vpcalib.sampling.chain import autocorr_time, read_chain, read_metadata
    from vpcalib.sampling.reparam import reparam_from_json

    chain, lp = read_chain(chain_path)
    N, W, P = chain.shape
    names = list(calib.names)
    wu = read_metadata(chain_path).get("warmup") or {}
    ad = wu.get("adaptation")
    M = np.asarray(ad["chol"], float) if ad else np.linalg.cholesky(calib.cov)
    centre = np.asarray(ad["centre"], float) if ad else np.asarray(calib.theta_hat, float)
    tau = autocorr_time(chain)
    order = np.argsort(-tau)
    x = chain[int(burn * N):].reshape(-1, P)
    sd, lap_sd, met_sd = x.std(0), np.sqrt(np.diag(calib.cov)), np.sqrt(np.sum(M * M, axis=1))
    # the chain's coordinates: the warm-up's refitted map (--reparam marginal), else the funnel
    fun = reparam_from_json((ad or {}).get("reparam") or wu.get("reparam"))
    print(f"[4] {N} steps x {W} walkers; median τ {np.median(tau):.1f}; metric: "
          f"{'the warm-up' if ad else 'Laplace'}'s" + (f", in {type(fun).__name__} coordinates "
                                                       "(metric sd below are of those coordinates)" if fun else ""))
    if fun is not None:         # the metric is the HMC coordinates' (θ for the others)
        chain = fun.from_theta(chain.reshape(-1, P)).reshape(N, W, P)
        x = fun.from_theta(x)
    for i in order[:n_show]:
        xi = x[:, i]
        skew = float(np.mean((xi - xi.mean()) ** 3) / xi.std() ** 3)
        print(f"    {names[i]:26s} τ {tau[i]:5.1f}  sd {sd[i]:.3f} (Laplace {lap_sd[i]:.3f}, metric {met_sd[i]:.3f}) "
              f"skew {skew:+.2f}  1-99 % {np.quantile(xi, .01):.2f}..{np.quantile(xi, .99):.2f} (θ̂ "
              f"{calib.theta_hat[i]:.2f})")
    z = np.linalg.solve(M, (x - centre).T).T
    ev, V = np.linalg.eigh(np.cov(z.T))
    proj = np.linalg.solve(M, (chain.reshape(-1, P) - centre).T).T.reshape(N, W, P) @ V
    tp = autocorr_time(proj)
    for k in (-1, -2):
        d = M @ V[:, k]
        load = ", ".join(f"{names[i]} {d[i] / met_sd[i]:+.2f}" for i in np.argsort(-np.abs(d / met_sd))[:3])
        print(f"    covariance in metric-whitened coordinates: eigenvalue {ev[k]:.1f} (τ {tp[k]:.1f}), "
              f"along {load} (in the metric's sd)")
    print(f"    eigenvalues: smallest {ev[0]:.2f}, median {np.median(ev):.2f}; a perfect linear metric gives 1")
    j = order[0]
    qs = np.quantile(x[:, j], [0, .25, .5, .75, 1])
    lpx = lp[int(burn * N):].reshape(-1)
    for a, b in zip(qs[:-1], qs[1:]):
        m = (x[:, j] >= a) & (x[:, j] <= b)
        s_o = np.delete(z[m].std(0), j)
        print(f"    {names[j]} in {a:6.2f}..{b:6.2f}: other parameters' sd (metric-whitened) mean {s_o.mean():.2f}, "
              f"max {s_o.max():.2f}; mean log p {lpx[m].mean():.1f}")


def profile_evaluations(calib, chain_path, reps: int = 5) -> None:
    """Part 5: ms per value-and-gradient call of all walkers (what a leapfrog step costs)."""
    import time

    from vpcalib.calibration.document import calibration_problem
    from vpcalib.posterior.batched import batched_log_posterior
    from vpcalib.posterior.run import initial_walkers
    from vpcalib.sampling.chain import read_chain

    chain, _ = read_chain(chain_path)
    W = chain.shape[1]
    problem = calibration_problem(calib)
    f = batched_log_posterior(problem, chunk=W)
    start = initial_walkers(calib.theta_hat, calib.cov, calib.lower, calib.upper, W, 0, 1.0, calib.std_errors)
    sets = {"chain's walkers (last steps)": chain[-reps:], "Laplace start draws": np.stack(
        [initial_walkers(calib.theta_hat, calib.cov, calib.lower, calib.upper, W, s, 1.0, calib.std_errors)
         for s in range(reps)])}
    f(start), f.value_and_grad(start)           # compile outside the timing
    n_chords = W * problem.n_photos
    for name, xs in sets.items():
        row = []
        for kind, fn in (("value", f), ("value and gradient", f.value_and_grad)):
            n0, f0 = f.counts()
            t = time.perf_counter()
            for x in xs:
                fn(x)
            ms = 1e3 * (time.perf_counter() - t) / len(xs)
            n1, f1 = f.counts()
            row.append(f"{kind} {ms:.0f} ms")
        print(f"[5] {name}: one call of {W} walkers x {problem.n_photos} chords: {', '.join(row)}; corrector left "
              f"{100 * (n1 - n0) / (len(xs) * n_chords):.1f} % of chords to Newton, "
              f"{100 * (f1 - f0) / (len(xs) * n_chords):.2f} % to the full minimiser")


if __name__ == "__main__":
    main()
