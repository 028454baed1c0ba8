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
