"""LaplaceMove: an independence Metropolis-Hastings proposal, so emcee still
samples the exact target even when the Laplace approximation is off."""
import emcee
import numpy as np
import pytest

from vpcalib.sampling.moves import LaplaceMove, default_moves, laplace_factor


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


class _Model:
    """The part of emcee's model a move sees: its random state."""

    def __init__(self, seed):
        self.random = np.random.RandomState(seed)


def test_hmc_samples_a_banana_the_laplace_approximation_gets_wrong():
    # x ~ N(0, 2²), y | x ~ N(b x², 1): curved and skewed in y, with
    # E y = 4b, var y = 1 + 32 b², cov(x, y) = 0; the move is preconditioned
    # by a wrong, axis-aligned "Laplace" factor centred at 0
    from emcee.state import State

    from vpcalib.sampling.moves import HMCMove

    b = 0.25

    def value_and_grad(t):
        x, y = t[:, 0], t[:, 1]
        r = y - b * x ** 2
        return -x ** 2 / 8 - r ** 2 / 2, np.stack([-x / 4 + 2 * b * x * r, -r], axis=1)

    mu, var = np.array([0.0, 4 * b]), np.array([4.0, 1 + 32 * b ** 2])
    move = HMCMove(value_and_grad, np.zeros(2), np.diag([1.5, 1.0]), step_size=0.3, n_steps=5)
    model = _Model(0)
    W, N, burn = 16, 3000, 300
    st = State(np.random.default_rng(1).normal(size=(W, 2)))
    st.log_prob = value_and_grad(st.coords)[0]
    out = np.empty((N, W, 2))
    acc = 0.0
    for k in range(N):
        st, a = move.propose(model, st)
        out[k] = st.coords
        acc += a.mean()
    x = out[burn:].reshape(-1, 2)
    tau = emcee.autocorr.integrated_time(out[burn:], quiet=True)
    n_eff = x.shape[0] / tau
    assert np.all(np.abs(x.mean(0) - mu) < 4 * np.sqrt(var / n_eff)), (x.mean(0), mu, tau)
    # sd of a sample variance ≈ var √((κ - 1) / n_eff), κ ≤ 5 for y here
    assert np.all(np.abs(x.var(0) - var) < 4 * var * np.sqrt(4 / n_eff)), (x.var(0), var, tau)
    assert abs(np.corrcoef(x.T)[0, 1]) < 4 / np.sqrt(n_eff.min())
    assert 0.5 < acc / N <= 1.0
    assert move.n_evals == N * 5 * W + W     # one start evaluation, then cached gradients


def test_hmc_in_emcee_resumes_identically():
    # the gradient cache is only a cache: a fresh move (as after a resume) gives the same chain
    from vpcalib.sampling.moves import HMCMove

    def value_and_grad(t):
        return -0.5 * np.sum(t ** 2, 1), -t

    def run(steps, p0, state=None):
        s = emcee.EnsembleSampler(4, 3, lambda t: value_and_grad(t)[0], vectorize=True,
                                  moves=[(HMCMove(value_and_grad, np.zeros(3), np.eye(3)), 1.0)])
        return s.run_mcmc(state if state is not None else p0, steps, progress=False), s

    p0 = np.random.default_rng(0).normal(size=(4, 3))
    rs = np.random.RandomState(3).get_state()
    full, _ = run(20, None, emcee.State(p0, random_state=rs))
    half, _ = run(10, None, emcee.State(p0, random_state=rs))
    rest, _ = run(10, None, half)
    np.testing.assert_array_equal(full.coords, rest.coords)


def test_hmc_bad_arguments():
    from vpcalib.sampling.moves import HMCMove

    with pytest.raises(ValueError, match="chol"):
        HMCMove(None, np.zeros(2), np.eye(3))
    with pytest.raises(ValueError, match="step_size"):
        HMCMove(None, np.zeros(2), np.eye(2), step_size=0.0)


def test_hmc_walker_outside_the_support_moves_in_and_none_moves_out():
    from emcee.state import State

    from vpcalib.sampling.moves import HMCMove

    def value_and_grad(t):       # N(0, 1) truncated to x > -1
        inside = t[:, 0] > -1.0
        return np.where(inside, -0.5 * t[:, 0] ** 2, -np.inf), np.where(inside[:, None], -t, 0.0)

    move = HMCMove(value_and_grad, np.zeros(1), np.eye(1), step_size=0.5, n_steps=3)
    st = State(np.array([[-1.2], [0.5], [-0.5], [1.0]]))
    st.log_prob = value_and_grad(st.coords)[0]
    model = _Model(0)
    moved_in = False
    for _ in range(50):
        st, _ = move.propose(model, st)
        assert np.all(np.isfinite(st.log_prob[1:]))   # walkers inside never leave the support
        moved_in |= bool(np.isfinite(st.log_prob[0]))
    assert moved_in
