"""emcee moves for a posterior with a good Laplace approximation.

The calibration ends at θ̂ with a Laplace covariance Σ (DESIGN §6). Where the
posterior is close to N(θ̂, Σ), an *independence* proposal drawn from a
heavy-tailed version of it decorrelates the chain in a few steps whatever
the dimension, while emcee's stretch move needs a τ that grows with P (tens
of steps at P = 3, hundreds at P = 30).

:class:`LaplaceMove` is a Metropolis-Hastings independence sampler
(:class:`emcee.moves.MHMove`): each walker proposes θ' ~ t_ν(θ̂, s²Σ) and
accepts with min(1, p(θ') q(θ) / (p(θ) q(θ'))), so the chain still targets
the exact posterior; the proposal only sets the speed. A multivariate-t
(ν = 10 by default) and s > 1 keep the proposal's tails heavier than the
posterior's, the condition for an independence sampler to be uniformly
ergodic. :func:`default_moves` mixes it with the stretch move, which keeps
exploring where the Laplace approximation is poor.

Both draw from emcee's own random state, so a resumed chain equals the
uninterrupted one.
"""
from __future__ import annotations

import numpy as np
from emcee.moves import MHMove, StretchMove
from emcee.moves.move import Move
from emcee.state import State


def laplace_factor(cov, std_errors=None, width=None) -> np.ndarray:
    """Lower Cholesky factor (P, P) of the Laplace covariance, with fallbacks.

    Where ``cov`` is not finite and positive definite its diagonal is used,
    with ``std_errors`` (P,) where they are finite and positive, and 1e-3 of
    the prior support ``width`` (P,) where nothing else is known.
    """
    cov = np.asarray(cov, float)
    P = cov.shape[0]
    try:
        if not np.all(np.isfinite(cov)):
            raise np.linalg.LinAlgError
        return np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        d = np.diag(cov)
        sd = np.sqrt(np.clip(d, 0, None)) if np.all(np.isfinite(d)) else np.zeros(P)
        if std_errors is not None:
            se = np.asarray(std_errors, float)
            sd = np.where(np.isfinite(se) & (se > 0), se, sd)
        fill = 1e-3 * np.asarray(width, float) if width is not None else np.ones(P)
        return np.diag(np.where(sd > 0, sd, fill))


class LaplaceMove(MHMove):
    """Independence proposals from a multivariate t around the Laplace optimum.

    Parameters
    ----------
    mean : (P,) array       θ̂
    chol : (P, P) array     lower Cholesky factor of the Laplace covariance
    scale : float, optional  proposal spread in Laplace standard deviations; default
                             1 + 0.5/√P (in P dimensions a wider proposal loses
                             acceptance like scale^P: 0.08 at 1.3 (ν 5) against 0.22 at 1.0
                             on the demo's 34-parameter calibration,
                             scripts/diagnose_posterior.py)
    dof : float             ν of the multivariate t (np.inf: Gaussian)
    """

    def __init__(self, mean, chol, scale: float | None = None, dof: float = 10.0):
        self.mean = np.asarray(mean, float)
        scale = 1.0 + 0.5 / np.sqrt(max(self.mean.size, 1)) if scale is None else scale
        self.chol = np.asarray(chol, float) * float(scale)
        if self.chol.shape != (self.mean.size, self.mean.size):
            raise ValueError(f"chol must be ({self.mean.size}, {self.mean.size}), got {self.chol.shape}")
        if not dof > 0 or not scale > 0:
            raise ValueError(f"scale and dof must be positive, got {scale}, {dof}")
        self.dof = float(dof)
        super().__init__(self._propose, ndim=self.mean.size)

    def log_density(self, theta) -> np.ndarray:
        """log q(θ) (K,) up to a constant, θ (K, P)."""
        z = np.linalg.solve(self.chol, (np.atleast_2d(theta) - self.mean).T)
        m = np.sum(z * z, axis=0)
        if np.isinf(self.dof):
            return -0.5 * m
        return -0.5 * (self.dof + self.mean.size) * np.log1p(m / self.dof)

    def _propose(self, coords, random):
        K, P = coords.shape
        z = random.randn(K, P)
        if np.isfinite(self.dof):
            z = z / np.sqrt(random.chisquare(self.dof, size=K) / self.dof)[:, None]
        new = self.mean + z @ self.chol.T
        # MHMove adds ln q(x; x') - ln q(x'; x); for an independence proposal
        # that is ln q(x) - ln q(x')
        return new, self.log_density(coords) - self.log_density(new)


class HMCMove(Move):
    """Hamiltonian Monte Carlo for every walker at once, preconditioned by the
    Laplace approximation.

    In whitened coordinates u = L⁻¹ (θ − θ̂) the posterior is close to
    N(0, I), where a leapfrog trajectory of length ≈ π/2 carries a walker to
    an almost independent point and is accepted almost always, whatever the
    dimension (the energy error grows like P ε⁴). Independence proposals
    (:class:`LaplaceMove`) instead fail in many dimensions: their typical
    point is √P standard deviations out, where small departures from the
    Gaussian add up. Each walker is its own chain (the walkers do not
    interact), so W < 2P walkers are fine.

    Parameters
    ----------
    value_and_grad : callable
        ``theta (W, P) -> (log p (W,), ∇ log p (W, P))``, e.g.
        :meth:`vpcalib.posterior.run.BatchedLogPosterior.value_and_grad`;
        -inf (and any gradient) outside the support.
    mean : (P,) array    θ̂
    chol : (P, P) array  lower Cholesky factor L of the Laplace covariance
    step_size : float    leapfrog step in whitened units, jittered ±20 % per
                         iteration so no trajectory length is exactly periodic
    n_steps : int        leapfrog steps per iteration (gradient evaluations)
    reparam : :class:`vpcalib.sampling.reparam.Funnel`, optional
        Nonlinear coordinates v = reparam.from_theta(θ) the trajectories run
        in (``mean`` and ``chol`` are then v's): the leapfrog integrates
        log p(θ(v)) + log |det ∂θ/∂v|, so the chain still targets p(θ); the
        walkers' positions and log-probabilities stay θ's.
    """

    def __init__(self, value_and_grad, mean, chol, step_size: float = 0.4, n_steps: int = 4,
                 reparam=None):
        self.value_and_grad = value_and_grad
        self.reparam = reparam
        self.mean = np.asarray(mean, float)
        self.chol = np.asarray(chol, float)
        if self.chol.shape != (self.mean.size, self.mean.size):
            raise ValueError(f"chol must be ({self.mean.size}, {self.mean.size}), got {self.chol.shape}")
        if not step_size > 0 or int(n_steps) < 1:
            raise ValueError(f"step_size must be positive and n_steps >= 1, got {step_size}, {n_steps}")
        self.step_size, self.n_steps = float(step_size), int(n_steps)
        self._cache = None      # (coords, ∇_u log p) of the last end point
        self.n_evals = 0        # walker evaluations (value and gradient)
        self.last_accept_prob = None    # (W,) min(1, exp(-ΔH)) of the last step (for step-size tuning)

    def _eval(self, u):
        """(log p(θ) (W,), log p̃(v) (W,), Lᵀ ∇_v log p̃ (W, P), ∇θ log p (W, P), θ (W, P)) at whitened ``u``."""
        v = self.mean + u @ self.chol.T
        if self.reparam is None:
            lp, g = self._value_and_grad(v)
            return lp, lp, g @ self.chol, g, v      # Lᵀ ∇θ, row-wise
        theta, logdet = self.reparam.to_theta(v)
        lp, g = self._value_and_grad(theta)
        return lp, lp + logdet, self._pulled(v, g), g, theta

    def _value_and_grad(self, theta):
        self.n_evals += theta.shape[0]
        lp, g = self.value_and_grad(theta)
        return np.asarray(lp, float), np.asarray(g, float)

    def _pulled(self, v, g_theta):
        """Lᵀ ∇_v log p̃ from ∇θ log p (W, P)."""
        if self.reparam is None:
            return g_theta @ self.chol
        with np.errstate(invalid="ignore", over="ignore"):
            return self.reparam.pull_grad(v, g_theta) @ self.chol

    def propose(self, model, state):
        coords = np.asarray(state.coords, float)
        W, P = coords.shape
        if self.reparam is None:
            v0, logdet0 = coords, 0.0
        else:
            v0 = self.reparam.from_theta(coords)
            logdet0 = self.reparam.to_theta(v0)[1]
        u0 = np.linalg.solve(self.chol, (v0 - self.mean).T).T
        lp0 = np.asarray(state.log_prob, float) + logdet0
        c = self._cache
        if c is not None and c[0].shape == coords.shape and np.array_equal(c[0], coords):
            gt0 = c[1]
        else:   # first step, or after a resume: the gradient is a pure function of θ,
            # taken at the stored θ itself (as the cache's was), not at
            # mean + u0 Lᵀ, which differs from it by rounding
            gt0 = self._value_and_grad(coords)[1]
        # the cache holds ∇θ; pulled back at v0 (a function of the stored θ) either way
        g0 = self._pulled(v0, gt0)
        g = g0
        rnd = model.random
        p = rnd.randn(W, P)
        eps = self.step_size * rnd.uniform(0.8, 1.2)
        h0 = -lp0 + 0.5 * np.sum(p * p, axis=1)
        u = u0.copy()
        with np.errstate(invalid="ignore", over="ignore"):
            p = p + 0.5 * eps * g
            for i in range(self.n_steps):
                u = u + eps * p
                lp_theta, lp, g, gt, theta = self._eval(u)
                p = p + (eps if i < self.n_steps - 1 else 0.5 * eps) * g
            h1 = -lp + 0.5 * np.sum(p * p, axis=1)
            dh = h0 - h1
        # nan (a diverged trajectory) rejects; +inf (a start outside the support) accepts
        accepted = np.isfinite(lp) & (np.log(rnd.rand(W)) < np.where(np.isnan(dh), -np.inf, dh))
        self.last_accept_prob = np.where(np.isfinite(lp) & ~np.isnan(dh), np.exp(np.minimum(dh, 0.0)), 0.0)
        new = State(theta, log_prob=lp_theta, blobs=None)
        state = self.update(state, new, accepted)
        self._cache = (np.array(state.coords, copy=True), np.where(accepted[:, None], gt, gt0))
        return state, accepted


def default_moves(mean, chol, laplace_weight: float = 0.8):
    """emcee ``moves``: LaplaceMove with probability ``laplace_weight``, the
    stretch move otherwise (``laplace_weight=0``: emcee's default; 1: Laplace
    only, so the walkers are independent chains and may be fewer than 2 P)."""
    if not 0.0 <= laplace_weight <= 1.0:
        raise ValueError(f"laplace_weight must be in [0, 1], got {laplace_weight}")
    if laplace_weight == 0.0:
        return [(StretchMove(), 1.0)]
    if laplace_weight == 1.0:
        return [(LaplaceMove(mean, chol), 1.0)]
    return [(LaplaceMove(mean, chol), laplace_weight), (StretchMove(), 1.0 - laplace_weight)]
