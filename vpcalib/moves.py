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
