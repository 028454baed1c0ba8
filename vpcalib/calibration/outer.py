"""The outer fit: Levenberg-Marquardt on the whitened residuals, Laplace errors,
the determinability report and a progress line."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from vpcalib.calibration.objective import jacobian_at, residuals_and_minima
from vpcalib.calibration.problem import CalibrationProblem, unpack_theta
from vpcalib.core import aot
from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.compile_note import compile_notice
from vpcalib.core.lm import OUTER, accept, damped, marquardt_diag, next_damping, predicted_decrease
from vpcalib.core.params import EnergyParams

# The kernel's rules (vpcalib.core.lm, OUTER) each as one compiled program:
# run eagerly on host arrays they compiled op by op (~40 small programs).
_damped_outer = jax.jit(lambda h, lam: damped(h, marquardt_diag(jnp.diag(h), lam, OUTER)))
_predicted_decrease = jax.jit(predicted_decrease)
_accept = jax.jit(accept)
_next_damping_outer = jax.jit(lambda lam, accepted: next_damping(lam, accepted, OUTER))


@dataclass(frozen=True)
class FitResult:
    """Result of :func:`fit`.

    Attributes
    ----------
    problem : CalibrationProblem   with theta_hat and y_warm set to the optimum
    theta : (P,) θ̂
    params : EnergyParams at θ̂
    std_errors : (P,) Laplace standard errors (nan where undetermined)
    cov : (P, P) Laplace covariance (JᵀJ)⁻¹, J the Jacobian of the whitened residuals
    loss : final outer loss;  loss_initial : at the start
    iterations, n_evals : int;  converged : bool;  message : str
    grad_norm : max |∂loss/∂θ| at θ̂
    history : list of (iteration, loss, lambda)
    determinability : list of dict per θ entry
    wall_s : fit wall time (s), compilation included on a first call
    """

    problem: CalibrationProblem
    theta: np.ndarray
    params: EnergyParams
    std_errors: np.ndarray
    cov: np.ndarray
    loss: float
    loss_initial: float
    iterations: int
    n_evals: int
    converged: bool
    message: str
    grad_norm: float
    history: list
    determinability: list
    wall_s: float


def fit(problem: CalibrationProblem, *, theta0=None, max_iter: int | None = None, tol: float | None = None,
        progress: Callable | None = None) -> FitResult:
    """Levenberg–Marquardt on the whitened outer residuals with implicit-diff Jacobians.

    Each iteration is one compiled call (R, J and y* at the trial point, all
    photos in one vmapped solve, warm-started from the last accepted y*).
    Stops when the relative loss decrease of an accepted step is below
    ``tol`` or the step is below ``tol`` relative to θ, or after ``max_iter``.

    Parameters
    ----------
    progress : callable(iteration, loss, lam, accepted), optional
    """
    cfg = problem.config
    max_iter = int(cfg["max_iter"] if max_iter is None else max_iter)
    tol = float(cfg["tol"] if tol is None else tol)
    t0 = time.perf_counter()
    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    theta = np.clip(np.asarray(problem.theta_hat if theta0 is None else theta0, float), lo, hi)
    noted = (compile_notice("calibration", f"{problem.targets.tip_mm.shape} {theta.shape} {problem.info.solver!r} "
                                           f"{problem.info.adjoint} {problem.info.config_json}") if progress is not None else lambda: None)
    r, y = residuals_and_minima(theta, problem)
    r, j = np.asarray(r), np.asarray(aot.call(jacobian_at, host_array(theta), y, problem))
    noted()
    loss = loss0 = float(r @ r)
    lam, n_evals, converged, message = 1e-2, 1, False, "max_iter reached"
    history = [(0, loss, lam)]
    it, n_rejected = 0, 0
    for it in range(1, max_iter + 1):
        g = j.T @ r
        h = j.T @ j
        # the kernel's rules (vpcalib.core.lm, OUTER) on host arrays; the box
        # is handled by clipping (the few bounded θ are rarely reached)
        step = np.linalg.solve(np.asarray(_damped_outer(h, lam)), -g)
        theta_t = np.clip(theta + step, lo, hi)
        dt = theta_t - theta
        # Decrease the Gauss-Newton model predicts for this step: when it is at
        # the level of the inner solver's noise, no step can do better.
        pred = float(_predicted_decrease(g, h, dt))
        if pred <= tol * loss + 1e-24:
            converged, message = True, "predicted decrease below tol"
            break
        r_t, y_t = residuals_and_minima(theta_t, problem, y)
        r_t = np.asarray(r_t)
        n_evals += 1
        loss_t = float(r_t @ r_t)
        accepted = bool(_accept(loss_t, loss))
        if accepted:
            rel = (loss - loss_t) / max(loss, 1e-300)
            small_step = np.max(np.abs(theta_t - theta)) <= tol * (1.0 + np.max(np.abs(theta)))
            theta, r, y, loss = theta_t, r_t, y_t, loss_t
            j = np.asarray(aot.call(jacobian_at, host_array(theta), y, problem))
            n_rejected = 0
        else:
            n_rejected += 1
        lam = float(_next_damping_outer(lam, accepted))
        history.append((it, loss, lam))
        if progress is not None:
            progress(it, loss, lam, accepted)
        if accepted and (rel < tol or small_step):
            converged, message = True, "relative loss decrease below tol"
            break
        if not accepted and np.max(np.abs(g)) < 1e-10 * max(1.0, loss):
            converged, message = True, "gradient below tolerance"
            break
        if lam > OUTER.lam_max or n_rejected >= 8:
            converged, message = True, "no further decrease possible (steps rejected)"
            break
    g = 2.0 * (j.T @ r)
    cov, se, det = laplace(j, problem)
    prob = problem.replace(theta_hat=host_array(theta), y_warm=y)
    return FitResult(problem=prob, theta=theta, params=unpack_theta(host_array(theta), problem),
                     std_errors=se, cov=cov, loss=loss, loss_initial=loss0, iterations=it,
                     n_evals=n_evals, converged=converged, message=message,
                     grad_norm=float(np.max(np.abs(g))), history=history, determinability=det,
                     wall_s=time.perf_counter() - t0)


#: Determinability thresholds on a posterior sd over the prior sd: below
#: DETERMINED_MAX "determined", below WEAK_MAX "weak", else "prior" (also the
#: posterior's own verdict, :mod:`vpcalib.posterior.verdict`, uses them).
DETERMINED_MAX = 0.25
WEAK_MAX = 0.75


def determinability_status(ratio: float) -> str:
    """"determined" / "weak" / "prior" for an sd over prior-sd ratio."""
    return "determined" if ratio < DETERMINED_MAX else ("weak" if ratio < WEAK_MAX else "prior")


def effective_prior_sd(prior_sd, prior_scale: float) -> np.ndarray:
    """The prior sd the determinability report compares with: ``prior_sd / sqrt(max(scale, 1))``
    (with the prior switched off, scale 0, a unit-scale prior).

    Parameters
    ----------
    prior_sd : (P,) float   the calibration's prior sd, θ units
    prior_scale : float     the prior precision multiplier
    """
    return np.asarray(prior_sd, float) / np.sqrt(max(float(prior_scale), 1.0))


def laplace(jac: np.ndarray, problem: CalibrationProblem):
    """Laplace covariance, standard errors and the determinability report.

    The loss is -2 log posterior, so the Gauss–Newton Hessian of the log
    posterior is JᵀJ and cov = (JᵀJ)⁻¹. For each θ entry the report gives
    its posterior sd, its prior sd and their ratio: near 1 the data say
    nothing and the prior holds the parameter (``"prior"``), below 0.5 the
    data determine it (``"determined"``), between: ``"weak"``
    (:func:`determinability_status`). With the prior
    switched off the report uses a unit-scale prior so that undetermined
    directions still show.
    """
    jac = np.asarray(jac)
    P = jac.shape[1]
    n_data = jac.shape[0] - P
    jd = jac[:n_data]
    sd_prior = np.asarray(problem.prior_sd)
    scale = float(problem.prior_scale)
    h = jac.T @ jac
    try:
        cov = np.linalg.inv(h) if scale > 0 else np.linalg.pinv(h, rcond=1e-12)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(h)
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    h_rep = jd.T @ jd + np.diag(max(scale, 1.0) / sd_prior ** 2)
    sd_rep = np.sqrt(np.diag(np.linalg.inv(h_rep)))
    ratio = sd_rep * np.sqrt(max(scale, 1.0)) / sd_prior
    det = []
    for k, n in enumerate(problem.theta_names):
        status = determinability_status(ratio[k])
        det.append({"name": n, "posterior_sd": float(sd_rep[k]), "prior_sd": float(sd_prior[k]),
                    "ratio": float(ratio[k]), "status": status})
    if scale == 0:
        se = np.where(ratio < 0.75, se, np.nan)
    return cov, se, det


def progress_printer(stream=None):
    """A ``progress(it, loss, lam, accepted)`` callback writing one line per iteration."""
    import sys

    stream = stream or sys.stderr

    def cb(it, loss, lam, accepted):
        stream.write(f"  iter {it:3d}  loss {loss:.6g}  lambda {lam:.1e}  {'ok' if accepted else 'rejected'}\n")
        stream.flush()

    return cb
