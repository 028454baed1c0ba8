"""Sampling a calibration's posterior: initial walkers, warm-up, the chain.

DESIGN §6. The log-posterior is the calibration's own
(:func:`vpcalib.calibration.objective.log_posterior`: the same whitened misfit as
``vpcalib calibrate``, the same weakly informative priors on a⁰ and
log-weights, the same gauge), jitted once and vmapped over walkers
(:func:`batched_log_posterior`, with the fast inner minima of
:mod:`vpcalib.posterior.density`); emcee runs it through
:func:`vpcalib.sampling.chain.run_chain` (``vectorize=True``, HDF5 backend,
autocorrelation stopping, resume).

A chain file remembers the calibration it was sampled from (path and
:func:`calibration_fingerprint`); resuming, summarising or tabulating with
another calibration is refused with a clear error.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from vpcalib.calibration.config import make_config
from vpcalib.calibration.document import CalibrationFile, calibration_problem
from vpcalib.calibration.problem import prior_of
from vpcalib.core.compile_note import compile_notice
from vpcalib.core.errors import InputError
from vpcalib.core.io import output_lock
from vpcalib.posterior.batched import batched_log_posterior
from vpcalib.posterior.verdict import laplace_reference
from vpcalib.sampling.chain import (
    MCMC_GROUP,
    ChainReport,
    SamplerSettings,
    _deferred_interrupts,
    min_walkers,
    read_chain,
    read_metadata,
    run_chain,
    write_metadata,
)
from vpcalib.sampling.moves import HMCMove, default_moves, laplace_factor
from vpcalib.sampling.reparam import Composed, Funnel, funnel_at, reparam_from_json, sinh_arcsinh_of
from vpcalib.sampling.warmup import Adaptation, WarmupSettings, n_leapfrog_for, warm_up
from vpcalib.sampling.workers import resolve_workers


def initial_walkers(theta_hat, cov, lower, upper, n_walkers: int, seed: int = 0,
                    scale: float = 1.0, std_errors=None) -> np.ndarray:
    """Walkers (W, P) around θ̂, spread by its Laplace covariance, all strictly
    inside the prior support ``lower < θ < upper``.

    ``scale`` multiplies the spread (1: a draw from the Laplace approximation,
    so burn-in is short). Where the covariance is not positive definite its
    diagonal (or ``std_errors``, or 1e-3 of the support width) is used.
    Draws outside the support are redrawn; after 100 tries the remaining ones
    are pulled inside (1e-3 of the width from the bound).
    """

    theta_hat = np.asarray(theta_hat, float)
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    P = theta_hat.shape[0]
    width = upper - lower
    chol = laplace_factor(cov, std_errors, width)
    rng = np.random.default_rng(seed)
    margin = 1e-3 * width
    centre = np.clip(theta_hat, lower + margin, upper - margin)
    out = centre + scale * rng.standard_normal((n_walkers, P)) @ chol.T
    for _ in range(100):
        bad = np.any((out <= lower) | (out >= upper), axis=1)
        if not bad.any():
            break
        out[bad] = centre + scale * rng.standard_normal((int(bad.sum()), P)) @ chol.T
    return np.clip(out, lower + margin, upper - margin)


#: Probability of the Laplace independence move per step (the rest: stretch),
#: for ``move="mixed"``.
DEFAULT_LAPLACE_WEIGHT = 0.8
#: The sampler's moves: "hmc" (:class:`vpcalib.sampling.moves.HMCMove`, the default)
#: or "mixed" (:func:`vpcalib.sampling.moves.default_moves`: Laplace independence +
#: stretch).
MOVES = ("hmc", "mixed")


def default_walkers(n_params: int, laplace_weight: float = 0.0, move: str = "mixed") -> int:
    """2 P + 2 when the stretch move is used (emcee needs at least 2 P);
    16 with HMC or Laplace moves only, whose walkers are independent chains
    (more walkers then only cost time per step; τ does not shrink)."""
    if move == "hmc" or laplace_weight >= 1.0:
        return 16
    w = 2 * n_params + 2
    return w + (w % 2)


#: HMC coordinates (``reparam``): "funnel" (:func:`funnel_of`: each a⁰ that a
#: fitted γ group pulls, non-centred by that group's log γ), "marginal" (the
#: funnel, and each log-weight through a sinh-arcsinh map fitted to the
#: warm-up's draws of it: :func:`marginal_refit`) or "none" (θ).
REPARAMS = ("funnel", "marginal", "none")


def funnel_of(calib: CalibrationFile) -> Funnel | None:
    """Non-centred coordinates (:class:`vpcalib.sampling.reparam.Funnel`) for the
    calibration's funnels: a relaxed angle a⁰ is pinned by the photos only as
    strongly as its γ weight pulls the joint towards it, so each a⁰ entry
    whose γ group is fitted is sampled relative to its conditional spread
    given that log γ (the benchmark's log γ[j2] sets a⁰[thumb.mcp_flex]'s sd
    from 0.026 to 0.24, scripts/diagnose_posterior.py). The model is fitted to
    the Laplace approximation at θ̂; None where it is unusable (covariance
    not positive definite) or no a⁰ is pulled by a fitted γ."""
    lay = calib.layout
    kinds, fields = lay.kinds, lay.fields
    sel = np.asarray(lay.s["gamma"])
    dep, scale = [], []
    for k, kind in enumerate(kinds):
        if kind != "a0":
            continue
        g = np.flatnonzero(sel[lay.rows_of(k)[0]])
        if g.size == 1 and fields[int(g[0])] == "gamma":
            dep.append(k)
            scale.append(int(g[0]))
    if not dep:
        return None
    try:
        cov = np.asarray(calib.cov, float)
        np.linalg.cholesky(0.5 * (cov + cov.T))
        precision = np.linalg.inv(cov)
    except np.linalg.LinAlgError:
        return None
    mean, sd, _, _ = prior_of(lay, make_config(calib.doc["config"]))
    dep, scale = np.array(dep), np.array(scale)
    f = funnel_at(calib.theta_hat, precision, dep, scale, mean[dep], sd[dep])
    return f if f.dep.size else None


def marginal_refit(calib: CalibrationFile, fun: Funnel | None):
    """``refit(draws θ (M, P)) -> map`` for the warm-up
    (:func:`vpcalib.sampling.warmup.warm_up`): a
    :class:`~vpcalib.sampling.reparam.SinhArcsinh` of every log-weight fitted to
    its marginal in the draws, composed with the funnel ``fun`` (which reads
    the log-weights it maps to). The benchmark's log γ[j2] has a flat tail
    and a wall; in the fitted z it is close to N(0, 1), so one step size
    serves both."""
    idx = np.flatnonzero(calib.layout.log_mask)

    def refit(draws):
        sas = sinh_arcsinh_of(draws, idx)
        return sas if fun is None else Composed((sas, fun))

    return refit if idx.size else None


def _laplace_in(reparam, centre, chol):
    """The Laplace factor (P, P) in the coordinates of ``reparam`` at θ-centre ``centre``:
    the θ covariance mapped through the inverse Jacobian there."""
    if reparam is None:
        return chol
    v = reparam.from_theta(centre[None])[0]
    Lv = np.linalg.solve(reparam.jacobian(v), chol)
    return np.linalg.cholesky(Lv @ Lv.T)


# ----------------------------------------------------------------- sampling

def check_same_calibration(meta: dict, calib: CalibrationFile, chain_path) -> None:
    """InputError unless a chain's metadata names this calibration."""
    fp = (meta.get("calibration") or {}).get("fingerprint")
    if fp != calib.fingerprint:
        was = (meta.get("calibration") or {}).get("path", "?")
        raise InputError(f"this chain was sampled from another calibration ({was}, fingerprint {fp}; "
                         f"{calib.path} has {calib.fingerprint})", path=str(chain_path),
                         field="/vpcalib@json.calibration",
                         fix="use the calibration that made the chain, or sample again without --resume")


def sample_posterior(calib: CalibrationFile, out, settings: SamplerSettings, **kw) -> ChainReport:
    """:func:`_sample_posterior` holding the chain file's lock (:func:`vpcalib.core.io.output_lock`):
    a second process sampling into the same file is refused with one line."""
    with output_lock(out, "this chain"):
        return _sample_posterior(calib, out, settings, **kw)


def _sample_posterior(calib: CalibrationFile, out, settings: SamplerSettings, *, n_walkers: int | None = None,
                      resume: bool = False, init_scale: float = 1.0, on_step=None, move: str = "hmc",
                      laplace_weight: float = DEFAULT_LAPLACE_WEIGHT, warmup=None,
                      on_warmup_step=None, workers: int | str = 1, reparam: str = "funnel") -> ChainReport:
    """Run (or resume) emcee on a calibration's posterior into ``out`` (HDF5).

    Moves (``move``): ``"hmc"``, :class:`vpcalib.sampling.moves.HMCMove`, after a
    warm-up (:mod:`vpcalib.sampling.warmup`; ``warmup`` a
    :class:`~vpcalib.sampling.warmup.WarmupSettings`, default its defaults, ``windows=()``
    for none) that moves its metric and step size from the Laplace
    approximation to the posterior; ``"mixed"``,
    :func:`vpcalib.sampling.moves.default_moves` (Laplace independence proposals with
    probability ``laplace_weight``, emcee's stretch move otherwise; 0:
    stretch only; no warm-up). The warm-up's result is stored in the chain
    file, window by window, so a resumed run uses the same move (and the
    stored warm-up settings, whatever ``warmup`` says). ``on_step`` is called
    with the chain's step count after every step, ``on_warmup_step`` with the
    warm-up's. ``workers`` processes share each evaluation
    (:mod:`vpcalib.sampling.workers`; ``"auto"``: one per core); the chain depends on
    it only through rounding (~1e-12 in log p), so resume with the same value
    for a bit-identical continuation. ``reparam`` (:data:`REPARAMS`, HMC
    only): the coordinates the HMC trajectories run in, "funnel" (default,
    :func:`funnel_of`) or "none"; the same posterior either way, stored in
    the chain file for a resume (a chain from before has none).
    """

    if move not in MOVES:
        raise InputError(f"unknown move {move!r}", field="--move", fix=f"use one of {', '.join(MOVES)}")
    P = len(calib.names)
    chol = laplace_factor(calib.cov, calib.std_errors, calib.upper - calib.lower)
    W = n_walkers or default_walkers(P, laplace_weight, move)
    need = min_walkers(P, [HMCMove(None, calib.theta_hat, chol)] if move == "hmc"
                       else default_moves(calib.theta_hat, chol, laplace_weight))
    if W % 2 or W < need:
        raise InputError(f"{W} walkers for {P} parameters", field="--walkers",
                         fix=f"use an even number >= {need}")
    meta_in = {}
    if resume and Path(out).exists():
        # check the file before compiling anything (the log-posterior builds
        # its anchor on first call): a wrong or damaged file fails fast
        meta_in = read_metadata(out)
        check_same_calibration(meta_in, calib, out)
        if meta_in.get("move", move) != move:
            raise InputError(f"this chain was sampled with --move {meta_in['move']}, not {move}", path=str(out),
                             field="/vpcalib@json.move", fix=f"resume with --move {meta_in['move']}")
    n_stored = read_chain(out)[0].shape[0] if meta_in else 0
    meta = {"calibration": {"path": os.path.abspath(calib.path), "fingerprint": calib.fingerprint},
            "theta_hat": calib.theta_hat.tolist(),
            "laplace_std": [None if not np.isfinite(v) else float(v) for v in calib.std_errors],
            "determined": calib.determined.tolist(), **laplace_reference(calib), "init_scale": init_scale,
            "move": move, "laplace_weight": laplace_weight}
    p0 = initial_walkers(calib.theta_hat, calib.cov, calib.lower, calib.upper, W, settings.seed,
                         init_scale, calib.std_errors)
    ad = wset = fun = refit = None
    if reparam not in REPARAMS:
        raise InputError(f"unknown reparametrisation {reparam!r}", field="--reparam",
                         fix=f"use one of {', '.join(REPARAMS)}")
    if move == "hmc":
        stored = meta_in.get("warmup")
        if stored is not None:              # a resumed run keeps its own warm-up and coordinates
            wset = WarmupSettings.from_json(stored["settings"])
            ad = Adaptation.from_json(stored["adaptation"])
            fun = reparam_from_json(stored.get("reparam"))
            reparam = meta_in.get("reparam") or "none"
        else:
            wset = WarmupSettings() if warmup is None else warmup
            if n_stored:                    # a chain from before warm-ups: the Laplace move it used
                wset = WarmupSettings(windows=())
            fun = funnel_of(calib) if reparam in ("funnel", "marginal") and not n_stored else None
            step0 = 0.4
            centre = np.asarray(calib.theta_hat, float)
            ad = Adaptation(centre=centre if fun is None else fun.from_theta(centre[None])[0],
                            chol=_laplace_in(fun, centre, chol), step_size=step0,
                            n_leapfrog=n_leapfrog_for(step0, wset.trajectory), coords=p0)
        if reparam == "marginal" and not n_stored:
            refit = marginal_refit(calib, fun)
        meta["reparam"] = (None if fun is None and refit is None else reparam)
        p0 = ad.coords
    # HMC: one log-posterior, anchored at θ̂, for the warm-up and the chain:
    # the corrector from an anchor elsewhere can certify another local minimum
    # of a chord's energy than the reference density's (tests showed it 1.5
    # Laplace sd out), so the anchor does not move
    chunk = W if move == "hmc" else W // 2
    n_proc = resolve_workers(workers, chunk)
    # the program's shapes follow from the calibration (its chords) and these
    noted = (compile_notice("sampler", f"{move} chunk={chunk} workers={n_proc} {calib.fingerprint}")
             if settings.progress or on_step is not None else lambda: None)   # a caller's step display too
    # the bilevel problem at θ̂ (the one solve; compiling happens here too)
    problem = calibration_problem(calib)
    with batched_log_posterior(problem, chunk=chunk, workers=n_proc) as log_prob:
        if not n_stored:
            _refuse_dead_start(log_prob(p0), calib)    # compiles here, outside the sampler's timing
        has_file = bool(meta_in)                       # a resumed file already has its groups
        report_extra = {"workers": n_proc}
        if move == "hmc":
            log_prob.value_and_grad(p0)
            noted()
            if len(ad.windows) < len(wset.windows):
                if not has_file:
                    _empty_chain_file(out, W, P)
                    has_file = True
                ad, stopped = _warm_up_stage(log_prob, ad, wset, chol, calib, out, meta, settings, on_warmup_step,
                                             fun, refit)
                if stopped is not None:
                    return stopped
            report_extra.update(warmup_steps=ad.n_steps, warmup_s=ad.wall_s)
            meta["warmup"] = {"settings": wset.to_json(), "adaptation": ad.to_json(), "complete": True,
                              "reparam": None if fun is None else fun.to_json()}
            # the chain runs in the coordinates the warm-up ended in
            chain_map = fun if ad.reparam is None else reparam_from_json(ad.reparam)
            moves = [(HMCMove(log_prob.value_and_grad, ad.centre, ad.chol, ad.step_size, ad.n_leapfrog,
                              reparam=chain_map), 1.0)]
            p0 = ad.coords
        else:
            noted()
            moves = default_moves(calib.theta_hat, chol, laplace_weight)
        rep = run_chain(log_prob, p0, out, settings, names=calib.names,
                        resume=resume or has_file, metadata=meta,
                        check_metadata=lambda m: check_same_calibration(m, calib, out), on_step=on_step,
                        moves=moves)
    return dataclasses.replace(rep, extra={**rep.extra, **report_extra})


def _warm_up_stage(log_prob, ad, wset, chol, calib: CalibrationFile, out, meta: dict, settings: SamplerSettings,
                   on_step, fun: Funnel | None = None, refit=None):
    """Run the rest of the HMC warm-up, checkpointing each window into the
    chain file's metadata. Returns (adaptation, None), or (adaptation, the
    report of a run interrupted during the warm-up)."""

    def checkpoint(a):
        write_metadata(out, {**meta, "names": list(calib.names), "warmup": {
            "settings": wset.to_json(), "adaptation": a.to_json(),
            "complete": len(a.windows) == len(wset.windows),
            "reparam": None if fun is None else fun.to_json()}})

    lower, upper = np.array(calib.lower, float), np.array(calib.upper, float)
    if fun is not None:             # the non-centred coordinates are unbounded
        lower[fun.dep], upper[fun.dep] = -np.inf, np.inf
    if refit is not None:           # so are the sinh-arcsinh ones
        lm = calib.layout.log_mask
        lower[lm], upper[lm] = -np.inf, np.inf
    centre = np.asarray(calib.theta_hat, float)
    checkpoint(ad)
    with _deferred_interrupts() as flag:
        ad, done = warm_up(log_prob, ad, _laplace_in(fun, centre, chol), wset,
                           lower, upper, seed=settings.seed,
                           on_window=checkpoint, on_step=on_step, stop=lambda: flag["sig"] is not None,
                           progress=settings.progress, reparam=fun, refit=refit,
                           laplace_in=lambda rp: _laplace_in(rp, centre, chol))
    if done:
        return ad, None
    P = len(calib.names)
    return ad, ChainReport(path=str(out), n_steps=0, n_walkers=ad.coords.shape[0], n_params=P,
                           names=tuple(calib.names), tau=np.full(P, np.nan), acceptance=float("nan"),
                           converged=False,
                           message=(f"interrupted during the warm-up ({len(ad.windows)} of "
                                    f"{len(wset.windows)} windows done); continue with --resume"),
                           stopped_by="interrupted", tau_factor=settings.tau_factor,
                           extra={"warmup_steps": ad.n_steps, "warmup_s": ad.wall_s})


def _refuse_dead_start(lp0, calib: CalibrationFile) -> None:
    if not np.any(np.isfinite(lp0)):
        raise InputError("the log-posterior is -inf at every starting walker", path=calib.path,
                         field="$.theta.values", fix="check the calibration converged (re-run calibrate)")


def _empty_chain_file(path, n_walkers: int, n_params: int) -> None:
    """A chain file with no steps yet (the warm-up's checkpoints live in its metadata)."""
    import emcee

    p = Path(path)
    if p.exists():
        p.unlink()
    p.parent.mkdir(parents=True, exist_ok=True)
    emcee.backends.HDFBackend(str(p), name=MCMC_GROUP).reset(n_walkers, n_params)


