"""Coverage of posterior intervals on synthetic players (DESIGN §6).

20 synthetic players (``random_player(seed)``, seeds 0..19), each measured on
2 fitted chords (C, G) plus 2 held-out chords (Am, Em) with 1.5° angle noise, calibrated
(3 parameters: one log-factor each for alpha, beta and the palm prior), then
sampled as `vpcalib sample` does (fast batched log-posterior, HMC move
preconditioned by the Laplace covariance) with short chains (6 walkers, 100
steps, first 20 discarded).

Accepted bands (seeds fixed, so the test is deterministic; the bands say
what a correct posterior gives with high probability):
* parameters: 60 intervals (20 players x 3). If the 90 % intervals are
  calibrated, the count covered is ~Binomial(60, 0.9): 54 ± 2.3; 3 sd gives
  [0.78, 1.0]. Short chains (~30 effective draws) add quantile error that
  widens the spread a little: accept [0.75, 1.0]. The 68 % intervals
  (Binomial sd 0.06) guard the other side (too wide intervals): [0.48, 0.88].
  Per parameter (20 players): >= 14 of 20 inside the 90 % interval (3 sd).
* held-out chord angles (angles the posterior leaves uncertain: predictive
  sd > 0.05°): same bands on the pooled fraction, which is a mean over
  correlated angles, so the band is set by the 20 players, not the angle count.
"""
import numpy as np
import pytest

from vpcalib.core.chords import analyse, load_library, select
from vpcalib.core.neck import NeckGeometry
from vpcalib.posterior.batched import batched_log_posterior
from vpcalib.posterior.predictive import predict_draws
from vpcalib.posterior.run import initial_walkers
from vpcalib.sampling.chain import SamplerSettings, read_chain, run_chain
from vpcalib.sampling.moves import HMCMove, laplace_factor

#: The end-to-end tier: `bash scripts/test.sh -m 'not slow'` skips it; CI runs it.
pytestmark = pytest.mark.slow

N_PLAYERS = 20
FIT = ["C", "G"]
HOLD = ["Am", "Em"]
W, STEPS, BURN = 6, 100, 20


@pytest.fixture(scope="module")
def runs(tmp_path_factory, calibrated_player):
    folder = tmp_path_factory.mktemp("coverage")
    hold_targets = [analyse(p, NeckGeometry()).targets for p in select(load_library("builtin"), HOLD)]
    out = []
    for seed in range(N_PLAYERS):
        syn = calibrated_player(seed, FIT, HOLD)
        res = syn.fit
        prob = res.problem
        p0 = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, W, seed=seed)
        lpf = batched_log_posterior(prob, chunk=W)
        moves = [(HMCMove(lpf.value_and_grad, res.theta,
                          laplace_factor(res.cov, width=np.asarray(prob.upper - prob.lower))), 1.0)]
        rep = run_chain(lpf, p0, folder / f"p{seed}.h5",
                        SamplerSettings(max_steps=STEPS, seed=seed, progress=False), names=prob.theta_names,
                        moves=moves)
        chain, _ = read_chain(folder / f"p{seed}.h5")
        draws = chain[BURN:].reshape(-1, chain.shape[2])
        sub = draws[np.random.default_rng(seed).choice(draws.shape[0], 120, replace=False)]
        pred = predict_draws(prob, sub, hold_targets, prob.hand)
        truth_a = np.stack([np.asarray(syn.measurements["photos"][k]["diagnostics"]["synthetic_truth"]["a"])
                            for k in syn.holdout])
        out.append({"theta_true": syn.theta_true, "draws": draws, "pred_a": pred.a, "truth_a": truth_a,
                    "report": rep, "names": prob.theta_names,
                    "rom_deg": np.degrees(np.asarray(prob.hand.rom_rad[..., 1] - prob.hand.rom_rad[..., 0])),
                    "determined": [d["status"] == "determined" for d in res.determinability]})
    return out


def _covered(lo_q, hi_q, samples, truth):
    lo, hi = np.quantile(samples, [lo_q, hi_q], axis=0)
    return (lo <= truth) & (truth <= hi)


def test_parameter_intervals_cover_the_truth(runs):
    assert all(all(r["determined"]) for r in runs), "test set-up: all 3 parameters should be determined"
    assert all(r["report"].n_steps == STEPS for r in runs)
    c90 = np.array([_covered(0.05, 0.95, r["draws"], r["theta_true"]) for r in runs])   # (20, 3)
    c68 = np.array([_covered(0.16, 0.84, r["draws"], r["theta_true"]) for r in runs])
    print("90% coverage per parameter", c90.mean(0), "pooled", c90.mean(), "68% pooled", c68.mean())
    assert 0.75 <= c90.mean() <= 1.0
    assert 0.48 <= c68.mean() <= 0.88
    assert np.all(c90.sum(0) >= 14), c90.sum(0)


def test_heldout_angle_intervals_cover_the_truth(runs):
    cov90, cov68, n = [], [], 0
    for r in runs:
        a = r["pred_a"]                              # (2 chords, 120 draws, 5, 4)
        sd_deg = a.std(1) * r["rom_deg"]             # predictive sd per angle, degrees
        sel = sd_deg > 0.05
        n += int(sel.sum())
        t = r["truth_a"]
        c9 = np.stack([_covered(0.05, 0.95, a[c], t[c]) for c in range(a.shape[0])])
        c6 = np.stack([_covered(0.16, 0.84, a[c], t[c]) for c in range(a.shape[0])])
        cov90.append(c9[sel].mean())
        cov68.append(c6[sel].mean())
    print("held-out angles:", n, "intervals; 90% coverage", np.mean(cov90), "68%", np.mean(cov68))
    assert n >= 100          # the test looks at many uncertain angles
    assert 0.75 <= np.mean(cov90) <= 1.0
    assert 0.48 <= np.mean(cov68) <= 0.88
