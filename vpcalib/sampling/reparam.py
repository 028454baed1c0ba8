"""Non-centred coordinates for a funnel: parameters whose spread is set by a log-scale.

A log-weight x (e.g. log γ of a joint group) sets how strongly the data pin
some other parameters y_k (e.g. those joints' relaxed angles a⁰): where the
weight is strong, y_k is pinned tightly by the photos; where it is weak, y_k
falls back to its prior. The posterior is then a funnel: y_k's conditional
sd changes ~10× along x, and no single linear metric (however dense) suits
both ends, so HMC's step size is set by the neck and its trajectories crawl
through the mouth. (scripts/diagnose_posterior.py part 4 shows it.)

:class:`Funnel` samples y_k in the non-centred coordinate

    u_k = (y_k − m_k(x)) / s_k(x),
    1 / s_k(x)² = 1 / σ_k² + exp(2 (x − x_k))        (prior + data precision),
    m_k(x) = s_k(x)² (μ_k / σ_k² + b_k exp(2 (x − x_k)))

(μ_k, σ_k the prior's mean and sd, x_k where the data's precision equals 1,
b_k the data's value). The data's precision grows like the weight squared
(the angle's pull is linear in the weight while the weight is weak). The map
v → θ (v: θ with y_k replaced by u_k) is a bijection with Jacobian
determinant ∏ s_k(x) (triangular: x itself is not changed), so sampling
p̃(v) = p(θ(v)) ∏ s_k(x) and mapping back samples p(θ) exactly; the model
only decides how well conditioned v is, not what is sampled.

:class:`SinhArcsinh` is a monotone 1-D map of some coordinates, fitted to
their marginals (:func:`fit_sinh_arcsinh`): a skewed marginal with a flat
tail on one side and a wall on the other (the benchmark's log γ[j2]) has
no single good HMC step (the wall wants a small one, the tail a large one);
sampled in z with x = ξ + η sinh((asinh z + ε) / δ), it is close to N(0, 1)
when x is close to the fitted sinh-arcsinh distribution. :class:`Composed`
chains such maps (z → x → θ), and :func:`reparam_from_json` reads any of them
back from a chain file. Every map has the same interface: ``to_theta``
(with log |det|), ``from_theta``, ``pull_grad``, ``jacobian``, ``to_json``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Funnel:
    """Non-centred coordinates for K parameters scaled by log-scale parameters.

    Attributes
    ----------
    dep : (K,) int         indices in θ of the scaled parameters y_k
    scale : (K,) int       index in θ of each one's log-scale x (not in ``dep``)
    prior_mean, prior_sd : (K,) float   μ_k, σ_k
    data_value : (K,) float             b_k
    x_ref : (K,) float                  x_k: exp(2 (x − x_k)) is the data's precision
    """

    dep: np.ndarray
    scale: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    data_value: np.ndarray
    x_ref: np.ndarray

    def __post_init__(self):
        for name in ("dep", "scale"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), int).reshape(-1))
        for name in ("prior_mean", "prior_sd", "data_value", "x_ref"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), float).reshape(-1))
        K = self.dep.size
        if any(getattr(self, n).size != K for n in ("scale", "prior_mean", "prior_sd", "data_value", "x_ref")):
            raise ValueError("dep, scale, prior_mean, prior_sd, data_value and x_ref must have one entry each")
        if np.unique(self.dep).size != K or np.intersect1d(self.dep, self.scale).size:
            raise ValueError("dep must be distinct and disjoint from scale")
        if not (np.all(self.prior_sd > 0) and np.all(np.isfinite(self.x_ref))
                and np.all(np.isfinite(self.data_value))):
            raise ValueError("prior_sd must be > 0 and x_ref, data_value finite")

    def _terms(self, x):
        """(w, prec, m, s) at log-scales ``x`` (W, K)."""
        w = np.exp(np.minimum(2.0 * (x - self.x_ref), 700.0))
        prec = 1.0 / self.prior_sd ** 2 + w
        m = (self.prior_mean / self.prior_sd ** 2 + self.data_value * w) / prec
        return w, prec, m, 1.0 / np.sqrt(prec)

    def to_theta(self, v) -> tuple[np.ndarray, np.ndarray]:
        """θ (W, P) and log |det ∂θ/∂v| (W,) of non-centred coordinates ``v`` (W, P)."""
        v = np.atleast_2d(np.asarray(v, float))
        _, prec, m, s = self._terms(v[:, self.scale])
        theta = v.copy()
        theta[:, self.dep] = m + s * v[:, self.dep]
        return theta, -0.5 * np.sum(np.log(prec), axis=1)

    def from_theta(self, theta) -> np.ndarray:
        """The inverse: v (W, P) of θ (W, P)."""
        theta = np.atleast_2d(np.asarray(theta, float))
        _, _, m, s = self._terms(theta[:, self.scale])
        v = theta.copy()
        v[:, self.dep] = (theta[:, self.dep] - m) / s
        return v

    def pull_grad(self, v, grad_theta) -> np.ndarray:
        """∇_v [log p(θ(v)) + log |det ∂θ/∂v|] (W, P) from ∇_θ log p (W, P)."""
        v = np.atleast_2d(np.asarray(v, float))
        g = np.atleast_2d(np.asarray(grad_theta, float))
        w, prec, m, s = self._terms(v[:, self.scale])
        u = v[:, self.dep]
        gd = g[:, self.dep]
        # dm/dx = 2 w (b − m) / prec, ds/dx = −w s / prec, d log s/dx = −w / prec
        dtheta_dx = 2.0 * w * (self.data_value - m) / prec - w * s / prec * u
        out = g.copy()
        out[:, self.dep] = gd * s
        contrib = gd * dtheta_dx - w / prec
        for k in range(self.dep.size):       # K is a handful; several y_k may share one x
            out[:, self.scale[k]] += contrib[:, k]
        return out

    def jacobian(self, v) -> np.ndarray:
        """∂θ/∂v (P, P) at one point ``v`` (P,)."""
        v = np.asarray(v, float)
        P = v.size
        w, prec, m, s = self._terms(v[self.scale])
        J = np.eye(P)
        J[self.dep, self.dep] = s
        J[self.dep, self.scale] += 2.0 * w * (self.data_value - m) / prec - w * s / prec * v[self.dep]
        return J

    def to_json(self) -> dict:
        return {k: getattr(self, k).tolist() for k in
                ("dep", "scale", "prior_mean", "prior_sd", "data_value", "x_ref")}

    @classmethod
    def from_json(cls, doc: dict) -> "Funnel":
        return cls(**doc)


def funnel_at(theta_hat, precision, dep, scale, prior_mean, prior_sd) -> Funnel:
    """The :class:`Funnel` that reproduces a Laplace approximation at θ̂.

    ``precision`` (P, P) is the inverse Laplace covariance; each y_k's
    conditional precision there, less its prior's, is the data's precision
    at x̂ (so x_k = x̂ − ½ log of it), and b_k is chosen so that m_k(x̂) =
    θ̂_k: at θ̂ the coordinates are centred. Entries the data do not pin at
    θ̂ (data precision below half the prior's) are left out.
    """
    theta_hat = np.asarray(theta_hat, float)
    Q = np.asarray(precision, float)
    dep, scale = np.asarray(dep, int), np.asarray(scale, int)
    mu, sd = np.asarray(prior_mean, float), np.asarray(prior_sd, float)
    d = np.diag(Q)[dep] - 1.0 / sd ** 2
    keep = np.isfinite(d) & (d > 0.5 / sd ** 2)
    d = np.where(keep, d, 1.0)
    x_hat = theta_hat[scale]
    x_ref = x_hat - 0.5 * np.log(d)
    prec = 1.0 / sd ** 2 + d
    b = (theta_hat[dep] * prec - mu / sd ** 2) / d
    return Funnel(dep[keep], scale[keep], mu[keep], sd[keep], b[keep], x_ref[keep])


# ------------------------------------------------------- marginal 1-D maps

@dataclass(frozen=True)
class SinhArcsinh:
    """A monotone sinh-arcsinh map of coordinates ``idx`` (the others unchanged).

    x_i = ξ_i + η_i sinh((asinh z_i + ε_i) / δ_i): if z_i ~ N(0, 1), x_i has
    Jones & Pewsey's (2009) sinh-arcsinh distribution (ε skew, δ tail weight:
    δ > 1 lighter tails than a Gaussian's). Bijective ℝ → ℝ, so no mass is
    cut off whatever the fit; log |dx/dz| = log η + log cosh a − log δ −
    ½ log(1 + z²), a = (asinh z + ε) / δ.

    Attributes
    ----------
    idx : (K,) int     indices of the mapped coordinates (distinct)
    loc, scale, skew, tail : (K,) float   ξ, η > 0, ε, δ > 0
    """

    idx: np.ndarray
    loc: np.ndarray
    scale: np.ndarray
    skew: np.ndarray
    tail: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "idx", np.asarray(self.idx, int).reshape(-1))
        for name in ("loc", "scale", "skew", "tail"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), float).reshape(-1))
        K = self.idx.size
        if any(getattr(self, n).size != K for n in ("loc", "scale", "skew", "tail")):
            raise ValueError("idx, loc, scale, skew and tail must have one entry each")
        if np.unique(self.idx).size != K:
            raise ValueError("idx must be distinct")
        if not (np.all(self.scale > 0) and np.all(self.tail > 0) and np.all(np.isfinite(self.loc))
                and np.all(np.isfinite(self.skew))):
            raise ValueError("scale and tail must be > 0, loc and skew finite")

    def _a(self, z):
        return (np.arcsinh(z) + self.skew) / self.tail

    def to_theta(self, v) -> tuple[np.ndarray, np.ndarray]:
        """x (W, P) and log |det ∂x/∂z| (W,) of coordinates ``v`` (W, P)."""
        v = np.atleast_2d(np.asarray(v, float))
        z = v[:, self.idx]
        a = self._a(z)
        out = v.copy()
        out[:, self.idx] = self.loc + self.scale * np.sinh(a)
        log_cosh = np.logaddexp(a, -a) - np.log(2.0)
        ld = np.log(self.scale) + log_cosh - np.log(self.tail) - 0.5 * np.log1p(z * z)
        return out, np.sum(ld, axis=1)

    def from_theta(self, theta) -> np.ndarray:
        """The inverse: z = sinh(δ asinh((x − ξ) / η) − ε)."""
        theta = np.atleast_2d(np.asarray(theta, float))
        out = theta.copy()
        y = (theta[:, self.idx] - self.loc) / self.scale
        out[:, self.idx] = np.sinh(self.tail * np.arcsinh(y) - self.skew)
        return out

    def _slope(self, z):
        return self.scale * np.cosh(self._a(z)) / (self.tail * np.sqrt(1.0 + z * z))

    def pull_grad(self, v, grad_theta) -> np.ndarray:
        """∇_z [f(x(z)) + log |det ∂x/∂z|] (W, P) from ∇_x f (W, P)."""
        v = np.atleast_2d(np.asarray(v, float))
        out = np.array(np.atleast_2d(grad_theta), float)
        z = v[:, self.idx]
        r = np.sqrt(1.0 + z * z)
        dld = np.tanh(self._a(z)) / (self.tail * r) - z / (r * r)
        out[:, self.idx] = out[:, self.idx] * self._slope(z) + dld
        return out

    def jacobian(self, v) -> np.ndarray:
        """∂x/∂z (P, P) at one point ``v`` (P,): diagonal."""
        v = np.asarray(v, float)
        J = np.eye(v.size)
        J[self.idx, self.idx] = self._slope(v[self.idx])
        return J

    def to_json(self) -> dict:
        return {"kind": "sinh_arcsinh", **{k: getattr(self, k).tolist()
                                           for k in ("idx", "loc", "scale", "skew", "tail")}}

    @classmethod
    def from_json(cls, doc: dict) -> "SinhArcsinh":
        return cls(**{k: v for k, v in doc.items() if k != "kind"})


#: Bounds of the fitted tail weight δ and skew ε (:func:`fit_sinh_arcsinh`):
#: a few hundred correlated warm-up draws cannot pin more extreme shapes.
TAIL_BOUNDS = (1.0 / 3.0, 3.0)
SKEW_BOUNDS = (-3.0, 3.0)


def sinh_arcsinh_logpdf(x, loc, scale, skew, tail) -> np.ndarray:
    """log density of the sinh-arcsinh distribution (the law of x(z), z ~ N(0, 1))."""
    y = (np.asarray(x, float) - loc) / scale
    b = tail * np.arcsinh(y) - skew
    z = np.sinh(b)
    return (np.log(tail) + np.logaddexp(b, -b) - np.log(2.0) - np.log(scale) - 0.5 * np.log1p(y * y)
            - 0.5 * z * z - 0.5 * np.log(2.0 * np.pi))


def fit_sinh_arcsinh(x) -> tuple[float, float, float, float]:
    """Maximum-likelihood (ξ, η, ε, δ) of a sinh-arcsinh law for draws ``x`` (M,).

    Fitted on the standardised draws with scipy's L-BFGS-B, δ and ε within
    :data:`TAIL_BOUNDS`, :data:`SKEW_BOUNDS`; started at the Gaussian
    (ε 0, δ 1), which it returns where the fit fails. Raises ValueError for
    fewer than 8 finite draws or draws with no spread.
    """
    from scipy.optimize import minimize

    x = np.asarray(x, float).reshape(-1)
    x = x[np.isfinite(x)]
    if x.size < 8 or not np.std(x) > 0:
        raise ValueError(f"need >= 8 finite draws with a spread, got {x.size}")
    m, s = float(np.mean(x)), float(np.std(x))
    xs = (x - m) / s

    def nll(p):
        return -float(np.mean(sinh_arcsinh_logpdf(xs, p[0], np.exp(p[1]), p[2], np.exp(p[3]))))

    lt = np.log(TAIL_BOUNDS)
    r = minimize(nll, np.zeros(4), method="L-BFGS-B",
                 bounds=[(-5.0, 5.0), (np.log(0.05), np.log(20.0)), SKEW_BOUNDS, (lt[0], lt[1])])
    p = r.x if np.all(np.isfinite(r.x)) and np.isfinite(r.fun) and r.fun <= nll(np.zeros(4)) else np.zeros(4)
    return m + s * float(p[0]), s * float(np.exp(p[1])), float(p[2]), float(np.exp(p[3]))


def sinh_arcsinh_of(draws, idx) -> SinhArcsinh:
    """:class:`SinhArcsinh` of coordinates ``idx`` fitted to ``draws`` (M, P) (x's marginals)."""
    draws = np.atleast_2d(np.asarray(draws, float))
    idx = np.asarray(idx, int).reshape(-1)
    fits = np.array([fit_sinh_arcsinh(draws[:, i]) for i in idx]).reshape(-1, 4)
    return SinhArcsinh(idx, fits[:, 0], fits[:, 1], fits[:, 2], fits[:, 3])


@dataclass(frozen=True)
class Composed:
    """Maps applied in turn from the sampler's coordinates to θ: θ = maps[-1](… maps[0](z)).

    log |det| adds up; gradients are pulled back through the maps in reverse.
    """

    maps: tuple

    def __post_init__(self):
        object.__setattr__(self, "maps", tuple(self.maps))
        if not self.maps:
            raise ValueError("Composed needs at least one map")

    def _forward(self, v):
        ys, ld = [np.atleast_2d(np.asarray(v, float))], 0.0
        for m in self.maps:
            y, l_ = m.to_theta(ys[-1])
            ys.append(y)
            ld = ld + l_
        return ys, ld

    def to_theta(self, v) -> tuple[np.ndarray, np.ndarray]:
        ys, ld = self._forward(v)
        return ys[-1], ld

    def from_theta(self, theta) -> np.ndarray:
        for m in reversed(self.maps):
            theta = m.from_theta(theta)
        return theta

    def pull_grad(self, v, grad_theta) -> np.ndarray:
        ys, _ = self._forward(v)
        g = grad_theta
        for m, y in zip(reversed(self.maps), reversed(ys[:-1])):
            g = m.pull_grad(y, g)
        return g

    def jacobian(self, v) -> np.ndarray:
        ys, _ = self._forward(np.asarray(v, float)[None])
        J = np.eye(ys[0].shape[1])
        for m, y in zip(self.maps, ys[:-1]):
            J = m.jacobian(y[0]) @ J
        return J

    def to_json(self) -> dict:
        return {"kind": "composed", "maps": [m.to_json() for m in self.maps]}


def reparam_from_json(doc: dict | None):
    """The map a chain file stores (None: θ itself); a document with no
    ``kind`` is a :class:`Funnel` (chain files from before the other maps)."""
    if doc is None:
        return None
    kind = doc.get("kind", "funnel")
    if kind == "funnel":
        return Funnel.from_json({k: v for k, v in doc.items() if k != "kind"})
    if kind == "sinh_arcsinh":
        return SinhArcsinh.from_json(doc)
    if kind == "composed":
        return Composed(tuple(reparam_from_json(d) for d in doc["maps"]))
    raise ValueError(f"unknown coordinate map {kind!r}")
