"""Non-centred funnel coordinates (vpcalib.sampling.reparam) and HMC in them."""
import emcee
import numpy as np
import pytest

from vpcalib.sampling.reparam import Funnel, funnel_at


def _funnel():
    # y1, y2 scaled by x0, y4 by x3
    return Funnel(dep=[1, 2, 4], scale=[0, 0, 3], prior_mean=[0.5, 0.3, 0.2], prior_sd=[0.25, 0.25, 0.3],
                  data_value=[0.4, 0.1, 0.5], x_ref=[-1.0, 0.5, 0.2])


def test_map_inverse_jacobian_and_gradient():
    f = _funnel()
    v = np.random.default_rng(0).normal(size=(4, 5)) * 2
    theta, logdet = f.to_theta(v)
    np.testing.assert_allclose(f.from_theta(theta), v, atol=1e-12)
    for i in range(4):
        J = f.jacobian(v[i])
        np.testing.assert_allclose(np.log(abs(np.linalg.det(J))), logdet[i], atol=1e-12)
        e = 1e-6
        num = np.stack([(f.to_theta(v[i] + e * d)[0][0] - f.to_theta(v[i] - e * d)[0][0]) / (2 * e)
                        for d in np.eye(5)], axis=1)
        np.testing.assert_allclose(J, num, atol=1e-7)
    c = np.arange(1.0, 6.0)

    def total(v):
        t, ld = f.to_theta(v)
        return -0.5 * np.sum(c * t ** 2, axis=1) + ld

    g = f.pull_grad(v, -c * f.to_theta(v)[0])
    e = 1e-6
    num = np.stack([(total(v + e * d) - total(v - e * d)) / (2 * e) for d in np.eye(5)], axis=1)
    np.testing.assert_allclose(g, num, atol=1e-7)


def test_fitted_at_a_laplace_point_is_centred_there():
    theta_hat = np.array([1.2, 0.3, 0.6])
    Q = np.array([[4.0, 1.0, 0.0], [1.0, 400.0, 0.0], [0.0, 0.0, 16.5]])
    f = funnel_at(theta_hat, Q, dep=[1, 2], scale=[0, 0], prior_mean=[0.5, 0.5], prior_sd=[0.25, 0.25])
    # entry 2 has data precision 0.5 < half the prior's 16: left out
    assert f.dep.tolist() == [1]
    v = f.from_theta(theta_hat[None])[0]
    assert v[1] == pytest.approx(0.0, abs=1e-12)
    assert 1.0 / f.jacobian(v)[1, 1] ** 2 == pytest.approx(400.0)


def test_bad_arguments():
    with pytest.raises(ValueError):
        Funnel(dep=[0], scale=[0], prior_mean=[0], prior_sd=[1], data_value=[0], x_ref=[0])
    with pytest.raises(ValueError):
        Funnel(dep=[1], scale=[0], prior_mean=[0], prior_sd=[0], data_value=[0], x_ref=[0])


class _Model:
    def __init__(self, seed):
        self.random = np.random.RandomState(seed)


def test_hmc_in_funnel_coordinates_samples_a_funnel_exactly():
    # x ~ N(0, 1.5²); y_k | x ~ N(c_k, s(x)²) with 1/s² = 4 + exp(2 (x − 0.5)):
    # y's sd goes from 0.5 to ~0.03 over x's range, Neal's funnel. The move's
    # coordinates use another, wrong model (x_ref, means), so only the
    # Jacobian makes the sampled distribution right: E x = 0, var x = 2.25,
    # E y_k = c_k, var y_k = E s(x)² (quadrature)
    from emcee.state import State

    from vpcalib.sampling.moves import HMCMove

    c = np.array([0.2, -0.1])

    def value_and_grad(t):
        x, y = t[:, 0], t[:, 1:]
        w = np.exp(2 * (x - 0.5))
        prec = 4.0 + w
        r = y - c
        lp = -x ** 2 / 4.5 + np.sum(0.5 * np.log(prec)[:, None] - 0.5 * prec[:, None] * r ** 2, axis=1)
        dx = -x / 2.25 + np.sum((0.5 / prec)[:, None] * 2 * w[:, None] - 0.5 * 2 * w[:, None] * r ** 2, axis=1)
        return lp, np.concatenate([dx[:, None], -prec[:, None] * r], axis=1)

    f = Funnel(dep=[1, 2], scale=[0, 0], prior_mean=[0.0, 0.0], prior_sd=[0.6, 0.4], data_value=[0.3, 0.0],
               x_ref=[0.9, 0.1])
    xs = np.linspace(-10, 10, 20001)
    px = np.exp(-xs ** 2 / 4.5)
    var_y = np.sum(px / (4.0 + np.exp(2 * (xs - 0.5)))) / np.sum(px)
    move = HMCMove(value_and_grad, np.zeros(3), np.diag([1.5, 1.0, 1.0]), step_size=0.3, n_steps=5, reparam=f)
    model = _Model(0)
    W, N, burn = 16, 2000, 200
    st = State(np.column_stack([np.random.default_rng(1).normal(size=W), np.tile(c, (W, 1))]))
    st.log_prob = value_and_grad(st.coords)[0]
    out = np.empty((N, W, 3))
    acc = 0.0
    for k in range(N):
        st, a = move.propose(model, st)
        out[k] = st.coords
        acc += a.mean()
    np.testing.assert_allclose(st.log_prob, value_and_grad(st.coords)[0])    # θ's density is stored
    x = out[burn:].reshape(-1, 3)
    tau = emcee.autocorr.integrated_time(out[burn:], quiet=True)
    n_eff = x.shape[0] / tau
    mu, var = np.array([0.0, *c]), np.array([2.25, var_y, var_y])
    assert np.all(np.abs(x.mean(0) - mu) < 4 * np.sqrt(var / n_eff)), (x.mean(0), mu, tau)
    # kurtosis of y (a scale mixture) is large: a loose bound on its variance, a tight one on x's
    assert abs(x[:, 0].var() - 2.25) < 4 * 2.25 * np.sqrt(2 / n_eff[0]), (x[:, 0].var(), tau)
    assert np.all(np.abs(x[:, 1:].var(0) - var_y) < 4 * var_y * np.sqrt(10 / n_eff[1:])), (x.var(0), var_y)
    assert 0.5 < acc / N <= 1.0


def test_hmc_in_funnel_coordinates_resumes_identically():
    # a fresh move (as after a resume) recomputes the gradient at the stored θ: the same chain
    from vpcalib.sampling.moves import HMCMove

    f = Funnel(dep=[1], scale=[0], prior_mean=[0.0], prior_sd=[0.5], data_value=[0.1], x_ref=[0.3])

    def value_and_grad(t):
        return -0.5 * np.sum(t ** 2, 1), -t

    def run(steps, state):
        s = emcee.EnsembleSampler(4, 3, lambda t: value_and_grad(t)[0], vectorize=True,
                                  moves=[(HMCMove(value_and_grad, np.zeros(3), np.eye(3), reparam=f), 1.0)])
        return s.run_mcmc(state, steps, progress=False)

    p0 = np.random.default_rng(0).normal(size=(4, 3))
    rs = np.random.RandomState(3).get_state()
    full = run(20, emcee.State(p0, random_state=rs))
    rest = run(10, run(10, emcee.State(p0, random_state=rs)))
    np.testing.assert_array_equal(full.coords, rest.coords)
    np.testing.assert_allclose(full.log_prob, value_and_grad(full.coords)[0])
