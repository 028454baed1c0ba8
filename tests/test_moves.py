"""LaplaceMove: an independence Metropolis-Hastings proposal, so emcee still
samples the exact target even when the Laplace approximation is off."""
import emcee
import numpy as np
import pytest

from vpcalib.moves import LaplaceMove, default_moves, laplace_factor


def test_proposal_log_ratio_is_q_old_minus_q_new():
    mean, chol = np.array([1.0, -2.0]), np.array([[2.0, 0.0], [0.5, 1.0]])
    m = LaplaceMove(mean, chol, scale=1.0, dof=np.inf)
    x = np.array([[0.0, 0.0], [3.0, -1.0]])
    new, f = m.get_proposal(x, np.random.RandomState(0))
    cov = chol @ chol.T

    def logq(t):
        d = t - mean
        return -0.5 * np.einsum("ki,ij,kj->k", d, np.linalg.inv(cov), d)

    np.testing.assert_allclose(f, logq(x) - logq(new))


def test_samples_a_gaussian_the_laplace_approximation_gets_wrong():
    # target N(mu, S); the move is centred 1 sd off with a 1.5x too wide,
    # differently correlated covariance: MH corrects it exactly
    rng = np.random.default_rng(0)
    mu = np.array([0.5, -1.0, 2.0])
    a = rng.normal(size=(3, 3))
    S = a @ a.T + 0.5 * np.eye(3)
    Si = np.linalg.inv(S)

    def lp(x):
        d = np.atleast_2d(x) - mu
        return -0.5 * np.einsum("ki,ij,kj->k", d, Si, d)

    chol = laplace_factor(1.5 * np.diag(np.diag(S)))
    W, N = 12, 3000
    s = emcee.EnsembleSampler(W, 3, lp, vectorize=True,
                              moves=default_moves(mu + np.sqrt(np.diag(S)), chol, 0.8))
    s.run_mcmc(mu + rng.normal(size=(W, 3)), N, progress=False)
    x = s.get_chain(discard=200, flat=True)
    tau = np.max(s.get_autocorr_time(discard=200, quiet=True))
    n_eff = x.shape[0] / tau
    se = np.sqrt(np.diag(S) / n_eff)
    assert np.all(np.abs(x.mean(0) - mu) < 4 * se), (x.mean(0), mu, se)
    np.testing.assert_allclose(np.cov(x.T), S, atol=0.15 * np.max(np.diag(S)))
    assert tau < 15  # stretch alone needs ~30-40 here


def test_bad_arguments():
    with pytest.raises(ValueError, match="chol"):
        LaplaceMove(np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="laplace_weight"):
        default_moves(np.zeros(2), np.eye(2), 1.5)


def test_factor_falls_back_to_standard_errors():
    cov = np.array([[1.0, 2.0], [2.0, 1.0]])          # not positive definite
    L = laplace_factor(cov, std_errors=[np.nan, 0.3], width=[10.0, 10.0])
    np.testing.assert_allclose(L, np.diag([1.0, 0.3]))
