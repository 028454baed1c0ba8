"""Non-centred funnel coordinates (vpcalib.sampling.reparam) and HMC in them."""
import json

import emcee
import numpy as np
import pytest

from vpcalib.sampling.reparam import (
    Composed,
    Funnel,
    SinhArcsinh,
    fit_sinh_arcsinh,
    funnel_at,
    reparam_from_json,
    sinh_arcsinh_of,
)


def _funnel():
    # y1, y2 scaled by x0, y4 by x3
    return Funnel(dep=[1, 2, 4], scale=[0, 0, 3], prior_mean=[0.5, 0.3, 0.2], prior_sd=[0.25, 0.25, 0.3],
                  data_value=[0.4, 0.1, 0.5], x_ref=[-1.0, 0.5, 0.2])


def _check_map(m, v, grad_atol):
    """``m``'s inverse, log-Jacobian and pulled-back gradient against finite differences
    at the rows of ``v`` (n, 5); returns ``m.to_theta(v)[0]``."""
    theta, logdet = m.to_theta(v)
    np.testing.assert_allclose(m.from_theta(theta), v, atol=1e-12)
    e = 1e-6
    for i in range(len(v)):
        J = m.jacobian(v[i])
        np.testing.assert_allclose(np.log(abs(np.linalg.det(J))), logdet[i], atol=1e-12)
        num = np.stack([(m.to_theta(v[i] + e * d)[0][0] - m.to_theta(v[i] - e * d)[0][0]) / (2 * e)
                        for d in np.eye(5)], axis=1)
        np.testing.assert_allclose(J, num, atol=1e-7)
    c = np.arange(1.0, 6.0)

    def total(v):
        t, ld = m.to_theta(v)
        return -0.5 * np.sum(c * t ** 2, axis=1) + ld

    g = m.pull_grad(v, -c * m.to_theta(v)[0])
    num = np.stack([(total(v + e * d) - total(v - e * d)) / (2 * e) for d in np.eye(5)], axis=1)
    np.testing.assert_allclose(g, num, atol=grad_atol)
    return theta


def test_map_inverse_jacobian_and_gradient():
    _check_map(_funnel(), np.random.default_rng(0).normal(size=(4, 5)) * 2, grad_atol=1e-7)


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


# ----------------------------------------------- sinh-arcsinh marginal maps

def _sas():
    return SinhArcsinh(idx=[0, 3], loc=[0.5, -1.0], scale=[1.2, 0.4], skew=[-0.7, 0.3], tail=[1.6, 0.7])


@pytest.mark.parametrize("which", ["sinh_arcsinh", "composed"])
def test_sinh_arcsinh_and_composed_maps_inverse_jacobian_gradient_json(which):
    # the sinh-arcsinh map alone, and composed with a funnel whose log-scale
    # (coordinate 0) it maps: θ = funnel(sas(z))
    m = _sas() if which == "sinh_arcsinh" else Composed((_sas(), _funnel()))
    v = np.random.default_rng(0).normal(size=(4, 5)) * 2
    theta = _check_map(m, v, grad_atol=1e-6)
    back = reparam_from_json(json.loads(json.dumps(m.to_json())))
    assert type(back) is type(m)
    np.testing.assert_array_equal(back.to_theta(v)[0], theta)
    # a funnel stored before maps had a kind still reads back as a funnel
    assert isinstance(reparam_from_json(_funnel().to_json()), Funnel) and reparam_from_json(None) is None


def _wall_logpdf(x):
    # a prior-like Gaussian tail (sd 1.5) to the left and a wall at 1.7 (width 0.08):
    # the benchmark's log γ[j2] in shape (skew < 0, light right tail)
    return -x ** 2 / 4.5 - np.logaddexp(0.0, (x - 1.7) / 0.08)


def test_pushforward_density_with_its_jacobian_is_the_same_distribution():
    # sampling z with log p(x(z)) + log |dx/dz| is sampling x: its z-density
    # integrates to x's normaliser, and x's moments computed in z equal x's
    m = SinhArcsinh(idx=[0], loc=[1.0], scale=[0.9], skew=[-0.8], tail=[1.7])
    xs = np.linspace(-15, 6, 400001)
    px = np.exp(_wall_logpdf(xs))
    Zx = np.trapezoid(px, xs)
    zs = np.linspace(-200, 200, 800001)     # x from −23 to 4.8
    xz, ld = m.to_theta(zs[:, None])
    pz = np.exp(_wall_logpdf(xz[:, 0]) + ld)
    Zz = np.trapezoid(pz, zs)
    np.testing.assert_allclose(Zz, Zx, rtol=1e-6)
    for k in (1, 2, 3):
        np.testing.assert_allclose(np.trapezoid(pz * xz[:, 0] ** k, zs) / Zz,
                                   np.trapezoid(px * xs ** k, xs) / Zx, rtol=1e-5, atol=1e-8)


def test_fit_makes_a_skewed_walled_marginal_close_to_gaussian():
    # draws of the walled density (rejection from its Gaussian envelope): skew ≈ −0.5;
    # through the fitted map z = x⁻¹(x) they are near N(0, 1), skew and kurtosis near 0
    rng = np.random.default_rng(2)
    x = rng.normal(0.0, 1.5, 200000)
    x = x[np.log(rng.random(x.size)) < -np.logaddexp(0.0, (x - 1.7) / 0.08)][:4000]
    skew = lambda a: float(np.mean((a - a.mean()) ** 3) / a.std() ** 3)     # noqa: E731
    assert skew(x) < -0.4
    m = sinh_arcsinh_of(x[:, None], [0])
    z = m.from_theta(x[:, None])[:, 0]
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1.0) < 0.05 and abs(skew(z)) < 0.1, (m, skew(z))
    assert m.tail[0] > 1.0 and m.skew[0] < 0.0       # lighter tails than a Gaussian's, skewed left
    # a Gaussian sample is fitted by (nearly) the identity shape
    g = sinh_arcsinh_of(rng.normal(2.0, 0.5, (4000, 1)), [0])
    assert abs(g.skew[0]) < 0.15 and abs(g.tail[0] - 1.0) < 0.1
    with pytest.raises(ValueError):
        fit_sinh_arcsinh(np.ones(20))


def test_hmc_in_sinh_arcsinh_coordinates_samples_the_walled_density_exactly():
    # x: the walled density, y | x ~ N(0.3 x, 0.5²); the move runs in z = the
    # map's inverse of x with a deliberately rough map (not the fit), so only
    # its Jacobian makes the sampled distribution right (quadrature moments)
    from emcee.state import State

    from vpcalib.sampling.moves import HMCMove

    def value_and_grad(t):
        x, y = t[:, 0], t[:, 1]
        r = y - 0.3 * x
        s = 1.0 / (1.0 + np.exp(-(x - 1.7) / 0.08))
        lp = _wall_logpdf(x) - 0.5 * r ** 2 / 0.25
        dx = -x / 2.25 - s / 0.08 + 0.3 * r / 0.25
        return lp, np.column_stack([dx, -r / 0.25])

    xs = np.linspace(-15, 6, 200001)
    px = np.exp(_wall_logpdf(xs))
    ex = np.trapezoid(px * xs, xs) / np.trapezoid(px, xs)
    vx = np.trapezoid(px * (xs - ex) ** 2, xs) / np.trapezoid(px, xs)
    m = SinhArcsinh(idx=[0], loc=[0.6], scale=[1.3], skew=[-0.5], tail=[1.4])
    move = HMCMove(value_and_grad, np.zeros(2), np.eye(2), step_size=0.35, n_steps=5, reparam=m)
    model = _Model(0)
    W, N, burn = 16, 1500, 100
    st = State(np.column_stack([np.random.default_rng(1).normal(0, 0.5, W), np.zeros(W)]))
    st.log_prob = value_and_grad(st.coords)[0]
    out = np.empty((N, W, 2))
    for k in range(N):
        st, _ = move.propose(model, st)
        out[k] = st.coords
    np.testing.assert_allclose(st.log_prob, value_and_grad(st.coords)[0])
    x = out[burn:].reshape(-1, 2)
    tau = emcee.autocorr.integrated_time(out[burn:], quiet=True)
    n_eff = x.shape[0] / tau
    mu, var = np.array([ex, 0.3 * ex]), np.array([vx, 0.09 * vx + 0.25])
    assert np.all(np.abs(x.mean(0) - mu) < 4 * np.sqrt(var / n_eff)), (x.mean(0), mu, tau)
    assert np.all(np.abs(x.var(0) - var) < 4 * var * np.sqrt(3 / n_eff)), (x.var(0), var, tau)


def test_warm_up_refits_the_coordinates_and_resumes_identically():
    # warm_up(refit=...) fits the map after each window but the last, records
    # it in the adaptation (JSON), and a resume from a refitted window's
    # checkpoint equals the uninterrupted warm-up
    from vpcalib.sampling.warmup import Adaptation, WarmupSettings, warm_up

    class Walled:
        def __call__(self, t):
            return self.value_and_grad(t)[0]

        def value_and_grad(self, t):
            t = np.atleast_2d(t)
            x, y = t[:, 0], t[:, 1]
            s = 1.0 / (1.0 + np.exp(-(x - 1.7) / 0.08))
            return _wall_logpdf(x) - 2.0 * y ** 2, np.column_stack([-x / 2.25 - s / 0.08, -4.0 * y])

    fits = []

    def refit(draws):
        fits.append(draws.shape)
        return sinh_arcsinh_of(draws, [0])

    def laplace_in(rp):
        v = rp.from_theta(np.zeros((1, 2)))[0]
        return np.diag(1.0 / np.diag(rp.jacobian(v))) @ np.diag([1.0, 0.5])

    lo, hi = np.full(2, -np.inf), np.full(2, np.inf)
    p0 = np.random.default_rng(0).normal(0, 0.3, (8, 2))
    start = Adaptation(np.zeros(2), np.diag([1.0, 0.5]), 0.4, 4, p0)
    ws = WarmupSettings(windows=(20, 40, 20))
    cps = []
    ad, done = warm_up(Walled(), start, np.diag([1.0, 0.5]), ws, lo, hi, seed=1, on_window=cps.append,
                       progress=False, refit=refit, laplace_in=laplace_in)
    assert done and len(fits) == 2 and fits[0] == (8 * 10, 2)
    assert cps[1].reparam is not None and ad.reparam == cps[1].reparam   # the last window keeps the map
    rp = reparam_from_json(ad.reparam)
    assert isinstance(rp, SinhArcsinh) and rp.skew[0] < 0.0
    back = Adaptation.from_json(json.loads(json.dumps(cps[0].to_json())))
    ad2, _ = warm_up(Walled(), back, np.diag([1.0, 0.5]), ws, lo, hi, seed=1, progress=False,
                     refit=refit, laplace_in=laplace_in)
    np.testing.assert_array_equal(ad2.coords, ad.coords)
    assert ad2.reparam == ad.reparam and ad2.step_size == ad.step_size
    with pytest.raises(ValueError, match="laplace_in"):
        warm_up(Walled(), start, np.eye(2), ws, lo, hi, progress=False, refit=refit)
