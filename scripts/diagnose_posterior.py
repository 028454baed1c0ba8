"""Diagnostics (not a test): how far a calibration's posterior is from its Laplace approximation.

Given a calibration.json and a chain sampled from it (``vpcalib sample``), prints

1. posterior sd / Laplace sd per parameter (chain's second half);
2. the spread of log(p/q) for independence proposals q: the joint Laplace over
   all parameters, and the conditional Laplace of the "determined" parameters
   with the others held at θ̂ (a small spread means q is close to p there),
   with the share of chords the fast log-posterior had to re-solve;
3. the acceptance of Laplace-move-only chains (``--steps`` steps from the
   chain's last state) for several proposals: the default, scale 1.3 / ν 5,
   Gaussian scale 1.0, and one centred on the chain's own mean and covariance.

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
    args = ap.parse_args()

    from vpcalib.calibration.document import calibration_problem, load_calibration
    from vpcalib.core.io import read_json
    from vpcalib.posterior.batched import batched_log_posterior
    from vpcalib.sampling.chain import SamplerSettings, read_chain, run_chain
    from vpcalib.sampling.moves import LaplaceMove, laplace_factor

    calib = load_calibration(args.calibration)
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

    variants = [("default (1 + 0.5/√P, ν 10)", mu, cov, None, 10.0), ("scale 1.3, ν 5", mu, cov, 1.3, 5.0),
                ("Gaussian, scale 1.0", mu, cov, 1.0, np.inf),
                ("pilot: chain mean and covariance", x.mean(0), np.cov(x.T), None, 10.0)]
    for name, m, c, s, nu in variants:
        move = LaplaceMove(m, laplace_factor(c, width=width), scale=s, dof=nu)
        with tempfile.TemporaryDirectory() as d:
            rep = run_chain(lpf, chain[-1], os.path.join(d, "c.h5"),
                            SamplerSettings(max_steps=args.steps, check_every=10 ** 6, progress=False),
                            names=calib.names, moves=[(move, 1.0)])
        print(f"[3] Laplace move only, {name}: acceptance {rep.acceptance:.3f} over {args.steps} steps")


if __name__ == "__main__":
    main()
