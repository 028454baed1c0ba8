"""The HMC warm-up: metric estimate, step-size tuning, checkpoint and resume."""
import os
import signal

import numpy as np
import pytest

from vpcalib.sampling.warmup import (
    Adaptation,
    WarmupSettings,
    metric_from_draws,
    n_leapfrog_for,
    warm_up,
    windows_for,
)


def test_metric_from_gaussian_draws():
    rng = np.random.default_rng(1)
    S = np.array([[4.0, 1.2, 0.0], [1.2, 1.0, -0.3], [0.0, -0.3, 0.25]])
    mu = np.array([1.0, -2.0, 0.5])
    x = mu + rng.standard_normal((20000, 3)) @ np.linalg.cholesky(S).T
    lap = np.diag([0.5, 0.5, 0.5])          # wrong scales and no correlation
    lo, hi = np.full(3, -10.0), np.full(3, 10.0)
    c, L = metric_from_draws(x, lap, lo, hi, shrink=0.0)
    np.testing.assert_allclose(c, mu, atol=0.05)
    np.testing.assert_allclose(L @ L.T, S, atol=0.08)
    # shrinking mixes in the Laplace covariance rescaled to the draws' sd:
    # the diagonal stays right, correlations shrink by (1 - shrink)
    _, L2 = metric_from_draws(x, lap, lo, hi, shrink=0.5)
    M = L2 @ L2.T
    np.testing.assert_allclose(np.diag(M), np.diag(S), rtol=0.05)
    np.testing.assert_allclose(M[0, 1], 0.5 * S[0, 1], rtol=0.1)
    # the centre stays inside the support
    c3, _ = metric_from_draws(x, lap, lo, np.array([10.0, 10.0, 0.0]))
    assert c3[2] < 0.0


def test_few_draws_still_give_a_positive_definite_metric():
    x = np.random.default_rng(0).standard_normal((3, 5))       # 3 draws, 5 parameters
    _, L = metric_from_draws(x, np.eye(5), np.full(5, -9.0), np.full(5, 9.0), shrink=0.2)
    assert np.all(np.linalg.eigvalsh(L @ L.T) > 0)


def test_settings_and_windows():
    assert windows_for(0) == ()
    assert windows_for(80) == (20, 40, 20) and sum(windows_for(101)) == 101
    with pytest.raises(ValueError, match=">= 16"):
        windows_for(10)
    with pytest.raises(ValueError, match=">= 16"):       # 12 would make windows of 3
        windows_for(12)
    assert min(windows_for(16)) == 4
    with pytest.raises(ValueError, match="target_accept"):
        WarmupSettings(target_accept=1.5)
    with pytest.raises(ValueError, match="windows"):
        WarmupSettings(windows=(2, 10))
    assert n_leapfrog_for(0.4, 1.6) == 4 and n_leapfrog_for(0.3, 1.6) == 6
    a = Adaptation(np.zeros(2), np.eye(2), 0.3, 6, np.ones((4, 2)), ({"steps": 4, "wall_s": 1.0},))
    b = Adaptation.from_json(a.to_json())
    assert b.step_size == 0.3 and b.n_steps == 4 and np.array_equal(b.coords, a.coords)


class _Gaussian:
    """A correlated Gaussian log-density with the BatchedLogPosterior interface."""

    def __init__(self, mu, S):
        self.mu, self.Si = mu, np.linalg.inv(S)

    def __call__(self, x):
        d = np.atleast_2d(x) - self.mu
        return -0.5 * np.einsum("ki,ij,kj->k", d, self.Si, d)

    def value_and_grad(self, x):
        d = np.atleast_2d(x) - self.mu
        return self(x), -d @ self.Si


def test_warm_up_learns_a_metric_the_laplace_start_gets_wrong():
    # target N(mu, S); the start is 3 sd off-centre with a 3x too narrow,
    # uncorrelated metric: after the warm-up the metric is close to S, the
    # centre near mu and the acceptance near its target
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    S = a @ a.T + 0.5 * np.eye(4)
    mu = np.array([1.0, -1.0, 0.5, 2.0])
    sd = np.sqrt(np.diag(S))
    target = _Gaussian(mu, S)

    L0 = np.diag(sd / 3)
    start = Adaptation(mu + 3 * sd, L0, 0.4, 4, mu + 3 * sd + 0.1 * rng.standard_normal((16, 4)))
    checkpoints = []
    ws = WarmupSettings(windows=(40, 200, 60))
    ad, done = warm_up(target, start, L0, ws, np.full(4, -50.0), np.full(4, 50.0), seed=3,
                       on_window=checkpoints.append, progress=False)
    assert done and ad.n_steps == 300 and len(checkpoints) == 3
    # the last window tunes only the step size, for the metric the chain will use
    np.testing.assert_array_equal(ad.chol, checkpoints[1].chol)
    assert ad.step_size != checkpoints[1].step_size
    np.testing.assert_allclose(ad.centre, mu, atol=0.3 * np.max(sd))
    M = ad.chol @ ad.chol.T
    np.testing.assert_allclose(np.sqrt(np.diag(M)), sd, rtol=0.35)
    assert 0.5 < ad.windows[-1]["acceptance"] < 0.8
    # resuming after the first window gives exactly the uninterrupted result
    ad2, _ = warm_up(target, checkpoints[0], L0, ws, np.full(4, -50.0), np.full(4, 50.0), seed=3, progress=False)
    np.testing.assert_array_equal(ad2.chol, ad.chol)
    np.testing.assert_array_equal(ad2.coords, ad.coords)


@pytest.mark.slow
@pytest.mark.parametrize("reparam", ["funnel", "marginal"])
def test_interrupted_warm_up_resumes_to_the_uninterrupted_chain(tmp_path, reparam):
    # a Ctrl-C in the second warm-up window stops the run; --resume redoes
    # that window only, and the chain equals the uninterrupted one (with
    # "marginal" the first window has refitted the coordinates: the resume
    # reads them back from the checkpoint)
    import vpcalib.calibration as cal
    from vpcalib.calibration.document import load_calibration
    from vpcalib.core.io import write_json
    from vpcalib.core.player import random_player
    from vpcalib.posterior.run import sample_posterior
    from vpcalib.posterior.synthetic import synthetic_calibration
    from vpcalib.sampling.chain import SamplerSettings, read_chain, read_metadata

    syn = synthetic_calibration(random_player(5), ["C", "G"], seed=5)
    write_json(tmp_path / "cal.json", cal.result_document(syn.fit, syn.measurements), "calibration")
    calib = load_calibration(tmp_path / "cal.json")
    s = SamplerSettings(max_steps=30, check_every=10, progress=False, tau_factor=1e6)
    ws = WarmupSettings(windows=(8, 8, 8))
    full = sample_posterior(calib, tmp_path / "a.h5", s, n_walkers=6, warmup=ws, reparam=reparam)
    assert full.n_steps == 30 and full.extra["warmup_steps"] == 24
    ad_full = read_metadata(tmp_path / "a.h5")["warmup"]["adaptation"]
    assert (ad_full["reparam"] is not None) == (reparam == "marginal")

    def ctrl_c(n):
        if n == 12:
            os.kill(os.getpid(), signal.SIGINT)

    part = sample_posterior(calib, tmp_path / "b.h5", s, n_walkers=6, warmup=ws, on_warmup_step=ctrl_c,
                            reparam=reparam)
    assert part.stopped_by == "interrupted" and "warm-up (1 of 3 windows done)" in part.message
    assert read_metadata(tmp_path / "b.h5")["warmup"]["complete"] is False
    # resumed with other warm-up settings: the stored ones win
    rest = sample_posterior(calib, tmp_path / "b.h5", s, n_walkers=6, resume=True,
                            warmup=WarmupSettings(windows=(4, 4, 4)), reparam="none")
    assert rest.n_steps == 30 and rest.extra["warmup_steps"] == 24
    a, lpa = read_chain(tmp_path / "a.h5")
    b, lpb = read_chain(tmp_path / "b.h5")
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(lpa, lpb)
    meta = read_metadata(tmp_path / "b.h5")["warmup"]
    assert meta["complete"] and len(meta["adaptation"]["windows"]) == 3
    assert meta["adaptation"]["reparam"] == ad_full["reparam"]
    # and a chain resumed after the warm-up keeps the adapted move
    more = sample_posterior(calib, tmp_path / "b.h5", SamplerSettings(max_steps=40, check_every=10,
                                                                        progress=False, tau_factor=1e6),
                            n_walkers=6, resume=True)
    assert more.n_steps == 40 and more.extra["warmup_steps"] == 24
    assert np.array_equal(read_chain(tmp_path / "b.h5")[0][:30], a)


class _Broken(_Gaussian):
    """A density whose gradient is wrong (a sign and a scale): every HMC trajectory is rejected."""

    def value_and_grad(self, x):
        v, g = super().value_and_grad(x)
        return v, -1e3 * g


def test_a_warm_up_that_accepts_nothing_says_what_to_do():
    import io

    mu, S = np.zeros(4), np.eye(4)
    start = Adaptation(mu, np.eye(4), 0.4, 4, 0.1 * np.random.default_rng(1).standard_normal((16, 4)))
    ws = WarmupSettings(windows=(8, 8))
    out = io.StringIO()
    warm_up(_Broken(mu, S), start, np.eye(4), ws, np.full(4, -50.0), np.full(4, 50.0), seed=1, stream=out)
    assert "WARNING: HMC accepts almost no step here" in out.getvalue() and "--move mixed" in out.getvalue()
    out = io.StringIO()
    warm_up(_Gaussian(mu, S), start, np.eye(4), ws, np.full(4, -50.0), np.full(4, 50.0), seed=1, stream=out)
    assert "warm-up window 2/2" in out.getvalue() and "WARNING" not in out.getvalue()
