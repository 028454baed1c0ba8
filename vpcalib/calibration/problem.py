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
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpcalib.calibration.config import make_config
from vpcalib.calibration.layout import (
    ThetaLayout,
    build_layout,
)
from vpcalib.core._jax import host_array, jax
from vpcalib.core.chords import ChordTargets, analyse, load_library, stack_targets
from vpcalib.core.energy import N_UNKNOWNS
from vpcalib.core.errors import InputError
from vpcalib.core.hand import DEFAULT_HAND_LENGTH_MM, HandGeometry, hand_from_length
from vpcalib.core.implicit import ADJOINTS
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import EnergyParams, load_params
from vpcalib.core.solve import POLISHED, LevenbergMarquardt, initial_guess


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


@jax.jit
def initial_batch(params: EnergyParams, targets: ChordTargets, hand: HandGeometry):
    """The core's default start y0 (N, 26) of each chord of a batch (one compiled program;
    an eager vmap would run, and compile, op by op)."""
    return jax.vmap(initial_guess, in_axes=(None, 0, None))(params, targets, hand)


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


def prior_of(layout: ThetaLayout, cfg: dict):
    """Prior (mean, sd, lower, upper), each (P,), of θ in ``layout`` under config ``cfg``."""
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
    hand, neck, lib_by_id = measurement_context(measurements, path, warnings)
    ref = load_params(cfg["reference"])
    photos = usable_photos(measurements, lib_by_id, neck, path, exclude, warnings)
    ids = [p["chord"] for _, p, _ in photos]
    if len(set(ids)) < 2:
        raise InputError(f"measurements cover {len(set(ids))} distinct chord(s) ({', '.join(sorted(set(ids)))})"
                         " after hold-out; calibration needs at least 2 (12+ recommended)",
                         path=path, field="$.photos",
                         fix=("label the photos' chords (labels.csv 'image,chord' beside them) and measure again"
                              if not ids and any(p.get("status") == "unlabelled" for p in measurements.get("photos", []))
                              else "photograph more chords (a⁰ of a pressing finger is not determined by one)"))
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
    mean, sd, lo, hi = prior_of(layout, cfg)
    # host_array: jnp.asarray of NumPy compiles a small program per shape
    tj = lambda x: host_array(x, dtype=float)  # noqa: E731
    info = ProblemInfo(chord_ids=tuple(ids),
                       images=tuple(str(p.get("image", "")) for _, p, _ in photos),
                       config_json=json.dumps(cfg, sort_keys=True), solver=solver,
                       adjoint=adjoint)
    prob = CalibrationProblem(
        targets=targets, hand=hand, a_hat=tj(a_hat), palm_hat=tj(np.stack(palm_hat)), w_a=tj(w_a),
        w_palm=tj(np.stack(w_palm)), layout=layout,
        prior_mean=tj(mean), prior_sd=tj(sd), prior_scale=tj(cfg["prior"]["scale"]), lower=tj(lo),
        upper=tj(hi), y_warm=host_array(np.zeros((len(ids), N_UNKNOWNS))), theta_hat=tj(mean), info=info)
    y0 = initial_batch(ref, targets, hand)
    return prob.replace(y_warm=y0)


def measurement_context(measurements: dict, path: str, warnings: list):
    if "hand" in measurements:
        try:
            hand = HandGeometry.from_json(measurements["hand"])
        except (TypeError, ValueError, KeyError) as e:
            raise InputError(f"hand geometry not understood ({e})", path=path, field="$.hand",
                             fix="write it with HandGeometry.to_json") from None
    else:
        hand = hand_from_length(DEFAULT_HAND_LENGTH_MM)
        warnings.append(f"measurements carry no fitted hand; using a {DEFAULT_HAND_LENGTH_MM:g} mm default hand")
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


def usable_photos(measurements, lib_by_id, neck, path, exclude, warnings):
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
