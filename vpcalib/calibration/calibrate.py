"""Calibration: fit a⁰ and the energy weights so the energy minimum matches the measurements.

Bilevel problem (DESIGN §6):

* inner: y*(θ; chord) = argmin over the box of E(y; params(θ), chord), the core
  minimiser, batched over the photos and differentiated implicitly
  (:mod:`vpcalib.core.implicit`);
* outer: θ̂ = argmin  Σ_photos |W_a (a*(θ) − â)|² + w_palm |W_p (palm*(θ) − palm̂)|²
  + prior(θ), where W_a, W_p whiten the measured angle / palm covariance of
  each photo (W Σ Wᵀ = I), solved by Levenberg–Marquardt on these whitened
  residuals with exact Jacobians from implicit differentiation.

Parameterisation θ (:class:`vpcalib.calibration.layout.ThetaLayout`, the
problem's ``layout``), relative to a reference parameter set (``"paper"`` by
default, which is also the prior mean):

* ``a0[finger.dof]``: relaxed normalised angles, absolute values;
* ``log_<w>[group]`` for w in alpha, beta, gamma, eta, palm_kappa: the log of a
  factor that multiplies the reference weights of that group; which entries
  form a group is the sharing choice (``"hand"``: one factor for all entries,
  ``"finger"``, ``"dof"``: per column / per palm position-vs-rotation,
  ``"joint"``: every entry, ``"fixed"``: not fitted). Entries that are 0 in the
  reference (unused couplings) stay 0;
* ``palm_offset[k]``: the palm-placement prior mean, absolute.

Gauge: E's minimiser is unchanged when all weights are scaled by one factor.
vpcalib fixes that scale by **not fitting the gamma group that holds the index
finger's MCP flexion** (γ₁₁, paper value 100): every fitted weight is relative
to it. :data:`GAUGE_ENTRY` names it.

Posterior (shared with the uncertainty stage): ``log_posterior(θ, problem) =
−½ (misfit + prior)``, the same misfit as the outer loss; the prior is
independent Gaussians on a⁰ (sd 0.25), on log-factors (sd 1.5) and on the
palm offset (30 mm, 0.3 rad), restricted to the support ``problem.lower ..
problem.upper``. ``prior.scale`` multiplies all prior precisions (0: no prior).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from vpcalib.calibration.layout import (
    GAUGE_ENTRY,
    ThetaLayout,
    build_layout,
    entry_name,
)
from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import ChordTargets, analyse, load_library, stack_targets
from vpcalib.core.energy import N_ANGLES, N_UNKNOWNS
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, hand_from_length
from vpcalib.core.implicit import ADJOINTS, argmin_batch, make_at_solution
from vpcalib.core.io import read_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import EnergyParams, load_params
from vpcalib.core.solve import POLISHED, LevenbergMarquardt, initial_guess

#: Sharing choices per field, and the default (what 12+ chords determine).
SHARING_CHOICES = {
    "a0": ("joint", "fixed"),
    "alpha": ("hand", "finger", "dof", "joint", "fixed"),
    "beta": ("hand", "finger", "dof", "joint", "fixed"),
    "gamma": ("hand", "finger", "dof", "joint", "fixed"),
    "eta": ("hand", "finger", "fixed"),
    "palm_kappa": ("hand", "dof", "joint", "fixed"),
    "palm_offset": ("joint", "fixed"),
}
DEFAULT_CONFIG = {
    "format": "vpcalib.calibration_config",
    "version": 1,
    "reference": "paper",
    "sharing": {"a0": "joint", "alpha": "hand", "beta": "hand", "gamma": "dof", "eta": "hand",
                "palm_kappa": "dof", "palm_offset": "joint"},
    "prior": {"scale": 1.0, "a0_sd": 0.25, "log_weight_sd": 1.5, "palm_offset_sd_mm": 30.0,
              "palm_offset_sd_rad": 0.3},
    "use_palm": True,
    "max_iter": 60,
    "tol": 1e-10,
    "holdout": [],
}


# --------------------------------------------------------------------------- config

def make_config(overrides: dict | None = None) -> dict:
    """DEFAULT_CONFIG updated (one level deep for dicts) with ``overrides``."""
    cfg = json.loads(json.dumps(DEFAULT_CONFIG))
    for k, v in (overrides or {}).items():
        if k not in cfg:
            raise InputError(f"unknown config key {k!r}", field=f"$.{k}",
                             fix=f"use {', '.join(x for x in cfg if x not in ('format', 'version'))}")
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            unknown = set(v) - set(cfg[k])
            if unknown:
                raise InputError(f"unknown key(s) {', '.join(sorted(unknown))}", field=f"$.{k}",
                                 fix=f"use {', '.join(cfg[k])}")
            cfg[k].update(v)
        else:
            cfg[k] = v
    for f, s in cfg["sharing"].items():
        if f not in SHARING_CHOICES:
            raise InputError(f"unknown sharing field {f!r}", field=f"$.sharing.{f}",
                             fix=f"use one of {', '.join(SHARING_CHOICES)}")
        if s not in SHARING_CHOICES[f]:
            raise InputError(f"sharing {s!r} not allowed for {f}", field=f"$.sharing.{f}",
                             fix=f"use one of {', '.join(SHARING_CHOICES[f])}")
    return cfg


def load_config(path: str | os.PathLike | None) -> dict:
    """Read a calibration config file (data_schema/calibration_config.schema.json)."""
    if path is None:
        return make_config()

    doc = read_json(path, "calibration_config")
    try:
        return make_config({k: v for k, v in doc.items() if k not in ("format", "version")})
    except InputError as e:
        raise InputError(e.message, path=str(path), field=e.field, fix=e.fix) from None


# --------------------------------------------------------------------------- problem

@dataclass(frozen=True)
class ProblemInfo:
    """Non-array facts about a problem (static under jit).

    Only ``solver`` and ``adjoint`` change the computation (array shapes carry
    the rest), so only they take part in equality: problems on other chords,
    configs or priors of the same sizes reuse compiled code. ``adjoint`` is
    the implicit derivative's reverse pass (:data:`vpcalib.core.implicit.ADJOINTS`).
    """

    chord_ids: tuple = field(compare=False)
    images: tuple = field(compare=False)
    config_json: str = field(compare=False)
    solver: LevenbergMarquardt = POLISHED
    adjoint: str = "structured"


@dataclass(frozen=True)
class CalibrationProblem:
    """Everything the outer loss and the posterior need (a pytree).

    Build with :func:`build_problem` (from a measurements document) or
    :func:`load_problem` (from a calibration.json). Passing it to a jitted
    function is cheap; two problems with the same chords and θ layout share
    compiled code.

    Attributes
    ----------
    targets : ChordTargets, batched (N photos)
    hand : HandGeometry
    a_hat : (N, 20) measured normalised angles (a.ravel() per photo)
    palm_hat : (N, 6) measured palm pose
    w_a : (N, 20, 20) whitening of a_cov (w Σ wᵀ = I)
    w_palm : (N, 6, 6) whitening of palm_cov, times sqrt(use_palm)
    layout : ThetaLayout, θ's layout over the reference parameters
      (:mod:`vpcalib.calibration.layout`; ``ref`` and ``s`` read through it)
    prior_mean, prior_sd : (P,) Gaussian prior per θ entry
    prior_scale : () prior precision multiplier (0: no prior)
    lower, upper : (P,) prior support (log_posterior is -inf outside)
    y_warm : (N, 26) inner start (the minima at theta_hat once calibrated)
    theta_hat : (P,) the current estimate (the prior mean before calibration)
    info : ProblemInfo (static)
    """

    targets: ChordTargets
    hand: HandGeometry
    a_hat: jax.Array
    palm_hat: jax.Array
    w_a: jax.Array
    w_palm: jax.Array
    layout: ThetaLayout
    prior_mean: jax.Array
    prior_sd: jax.Array
    prior_scale: jax.Array
    lower: jax.Array
    upper: jax.Array
    y_warm: jax.Array
    theta_hat: jax.Array
    info: ProblemInfo

    @property
    def theta_names(self) -> tuple:
        """Names of the P entries of θ, in order."""
        return self.layout.names

    @property
    def ref(self) -> EnergyParams:
        """The reference parameters (prior mean, entries θ does not move)."""
        return self.layout.ref

    @property
    def s(self) -> dict:
        """Selection matrices of θ into each parameter field (see ThetaLayout)."""
        return self.layout.s

    @property
    def n_photos(self) -> int:
        return len(self.info.chord_ids)

    @property
    def config(self) -> dict:
        return json.loads(self.info.config_json)

    def unpack(self, theta) -> EnergyParams:
        """θ (P,) -> EnergyParams (traceable)."""
        return self.layout.unpack(theta)

    def pack(self, params: EnergyParams) -> np.ndarray:
        """EnergyParams -> θ (P,) (least squares on the layout; exact when the
        parameters follow the sharing pattern and gauge)."""
        return self.layout.pack(params)

    def replace(self, **kw) -> "CalibrationProblem":
        return dataclasses.replace(self, **kw)


jax.tree_util.register_dataclass(
    CalibrationProblem,
    data_fields=["targets", "hand", "a_hat", "palm_hat", "w_a", "w_palm", "layout", "prior_mean",
                 "prior_sd", "prior_scale", "lower", "upper", "y_warm", "theta_hat"],
    meta_fields=["info"])


def unpack_theta(theta, problem: CalibrationProblem) -> EnergyParams:
    """θ (P,) -> EnergyParams: fitted entries from θ, the rest from the reference."""
    return problem.layout.unpack(theta)


def pack_theta(params: EnergyParams, problem: CalibrationProblem) -> np.ndarray:
    """EnergyParams -> θ (P,), by least squares over each group's entries."""
    return problem.layout.pack(params)


def _whitening(cov: np.ndarray, floor: float) -> np.ndarray:
    """W with W cov Wᵀ = I (eigenvalues floored at ``floor``²)."""
    cov = 0.5 * (cov + cov.T)
    lam, v = np.linalg.eigh(cov)
    lam = np.maximum(lam, floor ** 2)
    return (v / np.sqrt(lam)).T


def _prior(layout: ThetaLayout, cfg: dict):
    pr = cfg["prior"]
    P = layout.size
    mean, sd, lo, hi = np.zeros(P), np.ones(P), np.zeros(P), np.zeros(P)
    a0 = np.ravel(np.asarray(layout.ref.a0))
    off = np.asarray(layout.ref.palm_offset)
    for k, kind in enumerate(layout.kinds):
        r = int(layout.rows_of(k)[0])
        if kind == "a0":
            mean[k], sd[k], lo[k], hi[k] = a0[r], pr["a0_sd"], 0.0, 1.0
        elif kind == "palm_offset":
            sd[k] = pr["palm_offset_sd_mm"] if r < 3 else pr["palm_offset_sd_rad"]
            mean[k], lo[k], hi[k] = off[r], off[r] - 5 * sd[k], off[r] + 5 * sd[k]
        else:
            mean[k], sd[k], lo[k], hi[k] = 0.0, pr["log_weight_sd"], -7.0, 7.0
    return mean, sd, lo, hi


def _check_finite(arr, name, path, where):
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} holds NaN or infinity", path=path, field=f"{where}.{name}",
                         fix="re-run `vpcalib measure` for this photo or mark it status 'failed'")


def build_problem(measurements: dict, config: dict | None = None, *, path: str = "<measurements>",
                  exclude: tuple | list = (), solver: LevenbergMarquardt | None = None,
                  warnings: list | None = None, adjoint: str = "structured") -> CalibrationProblem:
    """The calibration problem of a measurements document (training photos only).

    Parameters
    ----------
    measurements : dict
        A document in the measurements format (data_schema/measurements.schema.json).
    config : dict, optional
        A config (see :func:`make_config`); default :data:`DEFAULT_CONFIG`.
    path : str
        File name, for messages.
    exclude : sequence of int
        Photo indices to leave out (held-out photos).
    warnings : list, optional
        Receives one string per photo skipped (status 'failed').
    adjoint : {"structured", "jaxopt"}
        Reverse pass of the inner minimum's implicit derivative: the
        structured VJP (default, faster) or jaxopt's ``custom_fixed_point``
        (:func:`vpcalib.core.implicit.make_at_solution`); same derivatives.

    Raises
    ------
    InputError
        For a chord not in the library, a non-finite or malformed measurement,
        a chord the library marks invalid, or fewer than 2 distinct chords.
    """
    cfg = make_config(config)
    warnings = [] if warnings is None else warnings
    solver = solver or POLISHED
    if adjoint not in ADJOINTS:
        raise InputError(f"unknown adjoint {adjoint!r}", field="--adjoint",
                         fix=f"use one of {', '.join(ADJOINTS)}")
    hand, neck, lib_by_id = _context(measurements, path, warnings)
    ref = load_params(cfg["reference"])
    photos = _usable_photos(measurements, lib_by_id, neck, path, exclude, warnings)
    ids = [p["chord"] for _, p, _ in photos]
    if len(set(ids)) < 2:
        raise InputError(f"measurements cover {len(set(ids))} distinct chord(s) ({', '.join(sorted(set(ids)))})"
                         " after hold-out; calibration needs at least 2 (12+ recommended)",
                         path=path, field="$.photos",
                         fix="photograph more chords (a⁰ of a pressing finger is not determined by one)")
    if len(set(ids)) < 6:
        warnings.append(f"only {len(set(ids))} distinct chords: many parameters will be set by the "
                        "prior (see the determinability report); 12+ chords recommended")
    targets = stack_targets([t for _, _, t in photos])
    a_hat = np.stack([np.ravel(np.asarray(p["a"], float)) for _, p, _ in photos])
    w_a = np.stack([_whitening(np.asarray(p["a_cov"], float), 1e-4) for _, p, _ in photos])
    use_palm = float(bool(cfg["use_palm"]))
    palm_hat, w_palm = [], []
    for _, p, _ in photos:
        if "palm" in p and "palm_cov" in p and use_palm:
            palm_hat.append(np.asarray(p["palm"], float))
            w_palm.append(_whitening(np.asarray(p["palm_cov"], float), 1e-3))
        else:
            palm_hat.append(np.zeros(6))
            w_palm.append(np.zeros((6, 6)))
    layout = build_layout(ref, cfg["sharing"])
    mean, sd, lo, hi = _prior(layout, cfg)
    tj = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    info = ProblemInfo(chord_ids=tuple(ids),
                       images=tuple(str(p.get("image", "")) for _, p, _ in photos),
                       config_json=json.dumps(cfg, sort_keys=True), solver=solver,
                       adjoint=adjoint)
    prob = CalibrationProblem(
        targets=targets, hand=hand, a_hat=tj(a_hat), palm_hat=tj(np.stack(palm_hat)), w_a=tj(w_a),
        w_palm=tj(np.stack(w_palm)), layout=layout,
        prior_mean=tj(mean), prior_sd=tj(sd), prior_scale=tj(cfg["prior"]["scale"]), lower=tj(lo),
        upper=tj(hi), y_warm=jnp.zeros((len(ids), N_UNKNOWNS)), theta_hat=tj(mean), info=info)
    y0 = jax.vmap(initial_guess, in_axes=(None, 0, None))(ref, targets, hand)
    return prob.replace(y_warm=y0)


def _context(measurements: dict, path: str, warnings: list):
    if "hand" in measurements:
        try:
            hand = HandGeometry.from_json(measurements["hand"])
        except (TypeError, ValueError, KeyError) as e:
            raise InputError(f"hand geometry not understood ({e})", path=path, field="$.hand",
                             fix="write it with HandGeometry.to_json") from None
    else:
        hand = hand_from_length(185.0)
        warnings.append("measurements carry no fitted hand; using a 185 mm default hand")
    try:
        neck = NeckGeometry.from_json(measurements["neck"]) if measurements.get("neck") else NeckGeometry()
    except (TypeError, ValueError) as e:
        raise InputError(f"neck geometry not understood ({e})", path=path, field="$.neck",
                         fix="write it with NeckGeometry.to_json or drop it for the default neck") from None
    src = measurements.get("chords_source", "builtin")
    if src != "builtin" and not os.path.isabs(src) and path not in ("", "<measurements>"):
        cand = Path(path).resolve().parent / src
        src = str(cand) if cand.exists() else src
    lib_by_id = {p.id: p for p in load_library(src)}
    return hand, neck, lib_by_id


def _usable_photos(measurements, lib_by_id, neck, path, exclude, warnings):
    out = []
    for k, p in enumerate(measurements.get("photos", [])):
        where = f"$.photos[{k}]"
        if k in set(exclude):
            continue
        if p.get("status") != "ok":
            warnings.append(f"photo {k} ({p.get('image', '?')}): status {p.get('status')!r}, skipped"
                            + (f" ({p['message']})" if p.get("message") else ""))
            continue
        cid = p.get("chord")
        if cid not in lib_by_id:
            close = ", ".join(sorted(lib_by_id)[:8])
            raise InputError(f"chord {cid!r} is not in the chord library "
                             f"({measurements.get('chords_source', 'builtin')})", path=path,
                             field=f"{where}.chord", fix=f"use a library id (e.g. {close}) or set chords_source")
        for name, shape in (("a", (5, 4)), ("a_cov", (20, 20)), ("palm", (6,)), ("palm_cov", (6, 6))):
            if name in p:
                arr = np.asarray(p[name], dtype=float)
                if arr.shape != shape:
                    raise InputError(f"{name} has shape {arr.shape}, expected {shape}", path=path,
                                     field=f"{where}.{name}")
                _check_finite(arr, name, path, where)
        cov = np.asarray(p["a_cov"], float)
        if np.min(np.linalg.eigvalsh(0.5 * (cov + cov.T))) < -1e-9 * max(1.0, np.max(np.abs(cov))):
            raise InputError("a_cov is not positive semi-definite", path=path, field=f"{where}.a_cov",
                             fix="a covariance must be symmetric with non-negative eigenvalues")
        an = analyse(lib_by_id[cid], neck)
        if an.status != "ok":
            raise InputError(f"chord {cid!r} cannot be played as written: {an.message}", path=path,
                             field=f"{where}.chord", fix="drop this photo or fix the library entry")
        out.append((k, p, an.targets))
    return out


# --------------------------------------------------------------------------- loss

def _inner(theta, y0, problem: CalibrationProblem):
    # through the shared jitted program: eager callers reuse its compilation,
    # traced callers inline it (it stays differentiable: implicit VJP)
    return _solve_batch(unpack_theta(theta, problem), problem.targets, problem.hand, y0,
                        _Static(problem.info.solver))


def _split_residuals(theta, y, problem: CalibrationProblem):
    """Whitened residuals: angles (N, 20), palm (N, 6), prior (P,)."""
    a = y[:, :N_ANGLES]
    palm = y[:, N_ANGLES:]
    ra = jnp.einsum("nij,nj->ni", problem.w_a, a - problem.a_hat)
    rp = jnp.einsum("nij,nj->ni", problem.w_palm, palm - problem.palm_hat)
    rprior = jnp.sqrt(problem.prior_scale) * (theta - problem.prior_mean) / problem.prior_sd
    return ra, rp, rprior


def outer_residuals(theta, problem: CalibrationProblem, y0=None):
    """Whitened outer residual vector R(θ) (N*26 + P,) and the inner minima y* (N, 26).

    |R|² is the outer loss; traceable and differentiable (implicitly).
    """
    y0 = problem.y_warm if y0 is None else y0
    y = _inner(theta, y0, problem)
    ra, rp, rprior = _split_residuals(theta, y, problem)
    return jnp.concatenate([ra.ravel(), rp.ravel(), rprior]), y


def outer_loss(theta, problem: CalibrationProblem, y0=None) -> jax.Array:
    """Σ (a* − â)ᵀ Σ⁻¹ (a* − â) + palm misfit + prior: the calibration objective (scalar)."""
    return jnp.sum(outer_residuals(theta, problem, y0)[0] ** 2)


def log_prior(theta, problem: CalibrationProblem) -> jax.Array:
    """Weakly informative prior (Gaussian, up to a constant) on its support; -inf outside."""
    theta = jnp.asarray(theta)
    inside = jnp.all((theta >= problem.lower) & (theta <= problem.upper))
    lp = -0.5 * problem.prior_scale * jnp.sum(((theta - problem.prior_mean) / problem.prior_sd) ** 2)
    return jnp.where(inside, lp, -jnp.inf)


def log_posterior(theta, problem: CalibrationProblem) -> jax.Array:
    """Log posterior density of θ (P,) given the measurements, up to a constant.

    ``-½ [Σ_photos (a*−â)ᵀΣ⁻¹(a*−â) + (palm*−palm̂)ᵀΣ_p⁻¹(palm*−palm̂)] + log_prior(θ)``,
    the same misfit as :func:`outer_loss` and the same gauge. Pure and
    jittable (``jax.jit(log_posterior)(theta, problem)``); vmap over θ with
    ``jax.vmap(log_posterior, in_axes=(0, None))`` for a batch of walkers.
    The inner minimiser starts at ``problem.y_warm`` (the minima at θ̂ after
    calibration). Returns -inf outside the prior support or when the inner
    solve gives a non-finite result.
    """
    theta = jnp.asarray(theta)
    lp = log_prior(theta, problem)
    th = jnp.clip(theta, problem.lower, problem.upper)  # keep the solve finite outside the support
    # Newton-polished minima: the plain solver's linear tail leaves errors
    # of ~0.05 in the log-density. (Sampling uses the faster, equal
    # :func:`vpcalib.posterior.density.log_posterior_batch`.)
    y = _solve_batch(unpack_theta(th, problem), problem.targets, problem.hand, problem.y_warm,
                     _Static(POLISHED))
    ra, rp, _ = _split_residuals(th, y, problem)
    ll = -0.5 * (jnp.sum(ra ** 2) + jnp.sum(rp ** 2))
    out = ll + lp
    return jnp.where(jnp.isfinite(out), out, -jnp.inf)


@jax.tree_util.register_static
@dataclass(frozen=True)
class _Static:
    solver: LevenbergMarquardt


@jax.jit
def _solve_batch(params: EnergyParams, targets: ChordTargets, hand: HandGeometry, y0, static: _Static):
    # The one compiled solve program (per batch size): calibration, prediction
    # and the synthetic generator all go through it.

    return argmin_batch(y0, params, targets, hand, static.solver)


@jax.jit
def _initial_batch(params: EnergyParams, targets: ChordTargets, hand: HandGeometry):
    return jax.vmap(initial_guess, in_axes=(None, 0, None))(params, targets, hand)


def solve_minima(theta, problem: CalibrationProblem, y0=None) -> jax.Array:
    """y* (N, 26) of the problem's photos at θ, warm-started at ``y0``
    (default ``problem.y_warm``); one compiled call."""
    y0 = problem.y_warm if y0 is None else y0
    return _solve_batch(unpack_theta(jnp.asarray(theta), problem), problem.targets, problem.hand, y0,
                        _Static(problem.info.solver))


@jax.jit
def _residuals_at(theta, y, problem: CalibrationProblem):
    ra, rp, rprior = _split_residuals(theta, y, problem)
    return jnp.concatenate([ra.ravel(), rp.ravel(), rprior])


def minima_sensitivity(theta, y, problem: CalibrationProblem) -> jax.Array:
    """dy*/dθ (N, 26, P) at the minima ``y`` (N, 26) of θ, by implicit
    differentiation (traceable).

    No solver runs here: :func:`vpcalib.core.implicit.make_at_solution` returns y
    and differentiates the fixed-point condition at it.
    """
    at = make_at_solution(adjoint=problem.info.adjoint)

    def one(yc, tc):
        _, vjp = jax.vjp(lambda th: at(yc, unpack_theta(th, problem), tc, problem.hand), theta)
        return jax.vmap(vjp)(jnp.eye(N_UNKNOWNS))[0]          # (26, P)

    return jax.vmap(one)(y, problem.targets)


@jax.jit
def _jacobian_at(theta, y, problem: CalibrationProblem):
    """dR/dθ (N*26 + P, P) at the minima ``y`` (N, 26) of θ."""
    dy = minima_sensitivity(theta, y, problem)                 # (N, 26, P)
    ja = jnp.einsum("nij,njp->nip", problem.w_a, dy[:, :N_ANGLES])
    jp = jnp.einsum("nij,njp->nip", problem.w_palm, dy[:, N_ANGLES:])
    jprior = jnp.sqrt(problem.prior_scale) * jnp.diag(1.0 / problem.prior_sd)
    P = theta.shape[0]
    return jnp.concatenate([ja.reshape(-1, P), jp.reshape(-1, P), jprior])


def residuals_and_minima(theta, problem: CalibrationProblem, y0=None):
    """(R (N*26 + P,), y* (N, 26)) at θ: solve, then whitened residuals."""
    theta = jnp.asarray(theta, dtype=float)
    y = solve_minima(theta, problem, y0)
    return _residuals_at(theta, y, problem), y


# --------------------------------------------------------------------------- fit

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
    r, y = residuals_and_minima(theta, problem)
    r, j = np.asarray(r), np.asarray(_jacobian_at(jnp.asarray(theta), y, problem))
    loss = loss0 = float(r @ r)
    lam, n_evals, converged, message = 1e-2, 1, False, "max_iter reached"
    history = [(0, loss, lam)]
    it, n_rejected = 0, 0
    for it in range(1, max_iter + 1):
        g = j.T @ r
        h = j.T @ j
        d = np.maximum(np.diag(h), 1e-12 * max(1.0, np.max(np.diag(h))))
        step = np.linalg.solve(h + lam * np.diag(d), -g)
        theta_t = np.clip(theta + step, lo, hi)
        dt = theta_t - theta
        # Decrease the Gauss-Newton model predicts for this step: when it is at
        # the level of the inner solver's noise, no step can do better.
        pred = -(2.0 * g @ dt + dt @ h @ dt)
        if pred <= tol * loss + 1e-24:
            converged, message = True, "predicted decrease below tol"
            break
        r_t, y_t = residuals_and_minima(theta_t, problem, y)
        r_t = np.asarray(r_t)
        n_evals += 1
        loss_t = float(r_t @ r_t)
        accepted = bool(np.isfinite(loss_t) and loss_t < loss)
        if accepted:
            rel = (loss - loss_t) / max(loss, 1e-300)
            small_step = np.max(np.abs(theta_t - theta)) <= tol * (1.0 + np.max(np.abs(theta)))
            theta, r, y, loss = theta_t, r_t, y_t, loss_t
            j = np.asarray(_jacobian_at(jnp.asarray(theta), y, problem))
            lam = max(lam / 5.0, 1e-9)
            n_rejected = 0
        else:
            lam *= 8.0
            n_rejected += 1
        history.append((it, loss, lam))
        if progress is not None:
            progress(it, loss, lam, accepted)
        if accepted and (rel < tol or small_step):
            converged, message = True, "relative loss decrease below tol"
            break
        if not accepted and np.max(np.abs(g)) < 1e-10 * max(1.0, loss):
            converged, message = True, "gradient below tolerance"
            break
        if lam > 1e10 or n_rejected >= 8:
            converged, message = True, "no further decrease possible (steps rejected)"
            break
    g = 2.0 * (j.T @ r)
    cov, se, det = laplace(j, problem)
    prob = problem.replace(theta_hat=jnp.asarray(theta), y_warm=y)
    return FitResult(problem=prob, theta=theta, params=unpack_theta(jnp.asarray(theta), problem),
                     std_errors=se, cov=cov, loss=loss, loss_initial=loss0, iterations=it,
                     n_evals=n_evals, converged=converged, message=message,
                     grad_norm=float(np.max(np.abs(g))), history=history, determinability=det,
                     wall_s=time.perf_counter() - t0)


def laplace(jac: np.ndarray, problem: CalibrationProblem):
    """Laplace covariance, standard errors and the determinability report.

    The loss is -2 log posterior, so the Gauss–Newton Hessian of the log
    posterior is JᵀJ and cov = (JᵀJ)⁻¹. For each θ entry the report gives
    its posterior sd, its prior sd and their ratio: near 1 the data say
    nothing and the prior holds the parameter (``"prior"``), below 0.5 the
    data determine it (``"determined"``), between: ``"weak"``. With the prior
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
        status = "determined" if ratio[k] < 0.25 else ("weak" if ratio[k] < 0.75 else "prior")
        det.append({"name": n, "posterior_sd": float(sd_rep[k]), "prior_sd": float(sd_prior[k]),
                    "ratio": float(ratio[k]), "status": status})
    if scale == 0:
        se = np.where(ratio < 0.75, se, np.nan)
    return cov, se, det


def determined_mask(result: FitResult, max_ratio: float = 0.25) -> np.ndarray:
    """(P,) bool: θ entries the data determine (posterior/prior sd below ``max_ratio``)."""
    return np.array([d["ratio"] < max_ratio for d in result.determinability])


# --------------------------------------------------------------------------- predict / evaluate

def minima(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
           solver: LevenbergMarquardt = POLISHED) -> jax.Array:
    """y* (N, 26) of a batch of chords under ``params``: the core minimiser from
    its default start, polished to an exact fixed point (as in the fit)."""
    return _solve_batch(params, targets, hand, _initial_batch(params, targets, hand), _Static(solver))


class Prediction(NamedTuple):
    """Energy minima of a batch: ``a`` (N, 5, 4) normalised, ``palm`` (N, 6), ``y`` (N, 26)."""

    a: np.ndarray
    palm: np.ndarray
    y: np.ndarray


def predict(params: EnergyParams, targets: ChordTargets, hand: HandGeometry,
            solver: LevenbergMarquardt = LevenbergMarquardt()) -> Prediction:
    """The energy minima of chords under ``params`` (see :func:`minima`)."""
    y = np.asarray(minima(params, targets, hand, solver))
    return Prediction(a=y[:, :N_ANGLES].reshape(-1, 5, 4), palm=y[:, N_ANGLES:], y=y)


def angle_errors_deg(a_pred, a_ref, hand: HandGeometry) -> np.ndarray:
    """Per-DOF angle differences in degrees, shape (N, 5, 4), from normalised (N, 5, 4)."""
    rng = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    return (np.asarray(a_pred) - np.asarray(a_ref)) * rng


def rms(x) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x ** 2)))


def photo_residuals(result: FitResult) -> list[dict]:
    """Per photo: chord, angle residual RMS/max (deg), chi² of angles and palm."""
    prob = result.problem
    y = np.asarray(prob.y_warm)
    ra, rp, _ = _split_residuals(jnp.asarray(result.theta), jnp.asarray(y), prob)
    err = angle_errors_deg(y[:, :N_ANGLES].reshape(-1, 5, 4), np.asarray(prob.a_hat).reshape(-1, 5, 4),
                           prob.hand)
    out = []
    for k, cid in enumerate(prob.info.chord_ids):
        out.append({"image": prob.info.images[k], "chord": cid, "rms_deg": rms(err[k]),
                    "max_abs_deg": float(np.max(np.abs(err[k]))),
                    "chi2_angles": float(np.sum(np.asarray(ra[k]) ** 2)),
                    "chi2_palm": float(np.sum(np.asarray(rp[k]) ** 2)),
                    "a_pred": y[k, :N_ANGLES].reshape(5, 4).tolist()})
    return out


def evaluate_holdout(measurements: dict, indices, params: EnergyParams, reference: EnergyParams,
                     *, path: str = "<measurements>", solver: LevenbergMarquardt | None = None) -> dict:
    """Predicted angles of held-out photos under θ̂ and under the reference preset.

    Errors are against the measured angles, and also against the true
    minimum when a synthetic photo carries ``diagnostics.synthetic_truth``.
    """
    solver = solver or POLISHED
    warns: list = []
    hand, neck, lib_by_id = _context(measurements, path, warns)
    keep = set(indices)
    photos = [x for x in _usable_photos(measurements, lib_by_id, neck, path, (), warns) if x[0] in keep]
    if not photos:
        return {"photos": [], "summary": {}}
    targets = stack_targets([t for _, _, t in photos])
    a_fit = predict(params, targets, hand, solver).a
    a_ref = predict(reference, targets, hand, solver).a
    rows, e_fit_m, e_ref_m, e_fit_t, e_ref_t = [], [], [], [], []
    for k, (idx, p, _) in enumerate(photos):
        a_meas = np.asarray(p["a"], float)
        row = {"index": idx, "image": p.get("image", ""), "chord": p["chord"],
               "rms_deg_vs_measured": rms(angle_errors_deg(a_fit[k], a_meas, hand)),
               "rms_deg_vs_measured_reference": rms(angle_errors_deg(a_ref[k], a_meas, hand)),
               "a_pred": a_fit[k].tolist()}
        e_fit_m.append(angle_errors_deg(a_fit[k], a_meas, hand))
        e_ref_m.append(angle_errors_deg(a_ref[k], a_meas, hand))
        truth = (p.get("diagnostics") or {}).get("synthetic_truth")
        if truth:
            a_true = np.asarray(truth["a"], float)
            row["rms_deg_vs_truth"] = rms(angle_errors_deg(a_fit[k], a_true, hand))
            row["rms_deg_vs_truth_reference"] = rms(angle_errors_deg(a_ref[k], a_true, hand))
            e_fit_t.append(angle_errors_deg(a_fit[k], a_true, hand))
            e_ref_t.append(angle_errors_deg(a_ref[k], a_true, hand))
        rows.append(row)
    summary = {"n": len(rows), "rms_deg_vs_measured": rms(e_fit_m),
               "rms_deg_vs_measured_reference": rms(e_ref_m)}
    if e_fit_t:
        summary["rms_deg_vs_truth"] = rms(e_fit_t)
        summary["rms_deg_vs_truth_reference"] = rms(e_ref_t)
    return {"photos": rows, "summary": summary}


def holdout_indices(measurements: dict, holdout, seed: int = 0) -> list[int]:
    """Photo indices to hold out: ``holdout`` is an int K (K distinct chords, chosen
    with ``seed``, all their photos) or a list of chord ids."""
    photos = measurements.get("photos", [])
    ok = [(k, p["chord"]) for k, p in enumerate(photos) if p.get("status") == "ok"]
    chords = sorted({c for _, c in ok})
    if isinstance(holdout, int):
        if holdout <= 0:
            return []
        if holdout > len(chords) - 2:
            raise InputError(f"cannot hold out {holdout} of {len(chords)} chords", field="--holdout",
                             fix="leave at least 2 chords for fitting")
        rng = np.random.default_rng(seed)
        names = set(rng.choice(chords, size=holdout, replace=False).tolist())
    else:
        names = set(holdout)
        missing = names - set(chords)
        if missing:
            raise InputError(f"held-out chord(s) {', '.join(sorted(missing))} have no usable photo",
                             field="--holdout", fix=f"choose among {', '.join(chords)}")
    return [k for k, c in ok if c in names]


# --------------------------------------------------------------------------- synthetic data

def synthetic_measurements(player, positions, noise_deg: float = 1.5, seed: int = 0, *,
                           cov_deg: float | None = None, palm_noise_mm: float | None = None,
                           palm_noise_rad: float | None = None, neck: NeckGeometry | None = None,
                           chords_source: str = "builtin",
                           solver: LevenbergMarquardt | None = None) -> dict:
    """A measurements document of a synthetic player (true minima + Gaussian noise).

    Parameters
    ----------
    player : vpcalib.core.player.Player
        Ground truth: hand and θ.
    positions : list of ChordPosition
        One photo per position (repeat a position for several photos).
    noise_deg : float
        Standard deviation of the angle noise per DOF, degrees (0: noise-free).
    seed : int
    cov_deg : float, optional
        The per-DOF standard deviation written into ``a_cov`` (degrees);
        default ``noise_deg``, or 1.5 when noise_deg is 0.
    palm_noise_mm, palm_noise_rad : float, optional
        Palm pose noise (position, rotation vector); default 2 mm and 0.02 rad,
        or 0 when ``noise_deg`` is 0. palm_cov always says 2 mm / 0.02 rad (or
        the noise given, if larger).

    Returns
    -------
    dict in the measurements format; each photo's ``diagnostics.synthetic_truth``
    holds the true a and palm. Measured angles are clipped to [0, 1] (the
    measurement stage fits within the range of motion).
    """
    neck = neck or NeckGeometry()
    solver = solver or POLISHED
    rng = np.random.default_rng(seed)
    ans = [analyse(p, neck) for p in positions]
    bad = [a for a in ans if a.status != "ok"]
    if bad:
        raise ValueError(f"position {bad[0].position.id} is invalid: {bad[0].message}")
    sol = predict(player.params, stack_targets([a.targets for a in ans]), player.hand, solver)
    rng_deg = np.degrees(np.asarray(player.hand.rom_rad[..., 1] - player.hand.rom_rad[..., 0])).ravel()
    cov_deg = (noise_deg if noise_deg > 0 else 1.5) if cov_deg is None else cov_deg
    sd_a = noise_deg / rng_deg
    cov_a = np.diag((cov_deg / rng_deg) ** 2)
    quiet = noise_deg == 0
    palm_noise_mm = (0.0 if quiet else 2.0) if palm_noise_mm is None else palm_noise_mm
    palm_noise_rad = (0.0 if quiet else 0.02) if palm_noise_rad is None else palm_noise_rad
    sd_p = np.array([palm_noise_mm] * 3 + [palm_noise_rad] * 3)
    cov_p = np.diag(np.maximum(sd_p, [2.0] * 3 + [0.02] * 3) ** 2)
    photos = []
    for k, an in enumerate(ans):
        a_true = np.asarray(sol.a[k]).ravel()
        p_true = np.asarray(sol.palm[k])
        a_m = np.clip(a_true + sd_a * rng.standard_normal(20), 0.0, 1.0)
        p_m = p_true + sd_p * rng.standard_normal(6)
        photos.append({"image": f"synthetic_{k:03d}_{an.position.id}.png", "chord": an.position.id,
                       "status": "ok", "a": a_m.reshape(5, 4).tolist(), "a_cov": cov_a.tolist(),
                       "palm": p_m.tolist(), "palm_cov": cov_p.tolist(), "neck_known": True,
                       "diagnostics": {"synthetic_truth": {"a": a_true.reshape(5, 4).tolist(),
                                                           "palm": p_true.tolist()}}})
    return {"format": "vpcalib.measurements", "version": 1, "chords_source": chords_source,
            "hand": player.hand.to_json(), "neck": neck.to_json(), "photos": photos}


# --------------------------------------------------------------------------- files

def sha256_of(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def result_document(result: FitResult, measurements: dict, *, measurements_path: str = "",
                    holdout: dict | None = None, warnings: list | None = None,
                    holdout_photos: list | None = None) -> dict:
    """The calibration.json document (data_schema/calibration.schema.json)."""
    prob = result.problem
    cfg = prob.config

    def f(x):
        return None if not np.isfinite(x) else float(x)

    theta = {"names": list(prob.theta_names), "values": [float(v) for v in result.theta],
             "std_errors": [f(v) for v in result.std_errors],
             "prior_mean": np.asarray(prob.prior_mean).tolist(), "prior_sd": np.asarray(prob.prior_sd).tolist(),
             "lower": np.asarray(prob.lower).tolist(), "upper": np.asarray(prob.upper).tolist(),
             "layout": prob.layout.to_json()}
    cov = np.where(np.isfinite(result.cov), result.cov, 0.0)
    doc = {
        "format": "vpcalib.calibration", "version": 1,
        "params": result.params.to_json(),
        "hand": prob.hand.to_json(),
        "reference": cfg["reference"],
        "gauge": {"fixed": f"{GAUGE_ENTRY[0]}[{entry_name(*GAUGE_ENTRY)}]",
                  "description": "the gamma group holding the index MCP flexion keeps its reference "
                                 "value; all fitted weights are relative to it"},
        "config": cfg,
        "theta": theta,
        "covariance": cov.tolist(),
        "determinability": result.determinability,
        "convergence": {"converged": bool(result.converged), "message": result.message,
                        "iterations": int(result.iterations), "n_evals": int(result.n_evals),
                        "loss_initial": float(result.loss_initial), "loss": float(result.loss),
                        "grad_norm": float(result.grad_norm), "wall_s": float(result.wall_s),
                        "history": [[int(i), float(lv), float(la)] for i, lv, la in result.history]},
        "residuals": photo_residuals(result),
        "holdout": holdout or {"photos": [], "summary": {}},
        "holdout_photos": list(holdout_photos or []),
        "warnings": list(warnings or []),
        "measurements": {"path": str(measurements_path),
                         "sha256": sha256_of(measurements_path) if measurements_path and
                         os.path.exists(measurements_path) else "",
                         "document": measurements},
    }
    return doc


def layout_of_document(doc: dict) -> ThetaLayout:
    """θ's layout of a calibration document: ``$.theta.layout`` over the
    config's reference, or (files written before the layout was stored) the
    layout the config's sharing gives."""
    cfg = make_config(doc["config"])
    ref = load_params(cfg["reference"])
    stored = doc["theta"].get("layout")
    layout = ThetaLayout.from_json(stored, ref) if stored else build_layout(ref, cfg["sharing"])
    if list(layout.names) != list(doc["theta"]["names"]):
        raise InputError("θ names do not match the stored layout", field="$.theta.layout",
                         fix="re-run `vpcalib calibrate`")
    return layout


def load_problem(calibration_json_path: str | os.PathLike) -> CalibrationProblem:
    """Rebuild the :class:`CalibrationProblem` of a calibration.json.

    Uses the measurements embedded in the file (the recorded path and sha256
    say where they came from), its config and hold-out list, and sets
    ``theta_hat`` to the calibrated θ̂ and ``y_warm`` to the minima there.
    """

    path = str(calibration_json_path)
    doc = read_json(path, "calibration")
    meas = doc["measurements"]["document"]
    prob = build_problem(meas, doc["config"], path=doc["measurements"].get("path") or path,
                         exclude=doc.get("holdout_photos", []))
    if list(prob.theta_names) != list(doc["theta"]["names"]):
        raise InputError("θ names in the file do not match its config", path=path, field="$.theta.names",
                         fix="re-run `vpcalib calibrate`")
    theta = jnp.asarray(doc["theta"]["values"], dtype=float)
    y = solve_minima(theta, prob)
    return prob.replace(theta_hat=theta, y_warm=y)


def progress_printer(stream=None):
    """A ``progress(it, loss, lam, accepted)`` callback writing one line per iteration."""
    import sys

    stream = stream or sys.stderr

    def cb(it, loss, lam, accepted):
        stream.write(f"  iter {it:3d}  loss {loss:.6g}  lambda {lam:.1e}  {'ok' if accepted else 'rejected'}\n")
        stream.flush()

    return cb
