"""The posterior of a calibration: log-probability wiring, sampling, summaries.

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
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import vpcalib.calibration as cal
from vpcalib import __version__
from vpcalib.calibration.document import load_problem
from vpcalib.calibration.objective import log_posterior
from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import chunk_starts, pad_array
from vpcalib.core.chords import load_library, select
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.player import Player
from vpcalib.posterior.density import log_posterior_and_grad_batch, log_posterior_batch, sampling_anchor
from vpcalib.sampling.chain import (
    MCMC_GROUP,
    ChainReport,
    SamplerSettings,
    _deferred_interrupts,
    acceptance_from_chain,
    autocorr_time,
    convergence,
    flat_draws,
    min_walkers,
    read_chain,
    read_metadata,
    run_chain,
    write_metadata,
)
from vpcalib.sampling.moves import HMCMove, default_moves, laplace_factor
from vpcalib.sampling.warmup import Adaptation, WarmupSettings, n_leapfrog_for, warm_up
from vpcalib.sampling.workers import HelperPool, resolve_workers

SUMMARY_FORMAT = "vpcalib.posterior_summary"
#: Draws kept in a summary file for posterior-predictive tables.
SUMMARY_DRAWS = 200


@dataclass(frozen=True)
class Calibration:
    """A calibration.json, read for sampling.

    Attributes
    ----------
    path : str
    problem : vpcalib.calibration.problem.CalibrationProblem
        With ``theta_hat`` = θ̂ and the inner warm start at θ̂.
    names : tuple of str            θ names (P,)
    theta_hat : (P,) ndarray        the calibration optimum
    cov : (P, P) ndarray            its Laplace covariance
    std_errors : (P,) ndarray       Laplace standard errors (nan if undetermined)
    lower, upper : (P,) ndarray     the prior support
    determined : (P,) bool          the calibration's "determined" parameters
    fingerprint : str               see :func:`calibration_fingerprint`
    neck : dict or None             the measurements' neck (JSON)
    """

    path: str
    problem: object
    names: tuple
    theta_hat: np.ndarray
    cov: np.ndarray
    std_errors: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    determined: np.ndarray
    fingerprint: str
    neck: dict | None = None


def calibration_fingerprint(doc: dict) -> str:
    """sha256 (first 16 hex) of what defines a calibration's posterior:
    θ names and values, covariance, config, hand and the embedded measurements.
    Formatting and timing fields do not enter."""
    keys = ("theta", "covariance", "config", "hand", "reference")
    core = {k: doc.get(k) for k in keys}
    meas = doc.get("measurements") or {}
    core["measurements"] = meas.get("document", meas.get("sha256"))
    blob = json.dumps(core, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def load_calibration(path) -> Calibration:
    """Read a calibration.json and rebuild its problem (InputError if unusable)."""

    path = str(path)
    doc = read_json(path, "calibration")
    problem = load_problem(path)
    names = tuple(doc["theta"]["names"])
    theta = np.asarray(doc["theta"]["values"], float)
    P = len(names)
    se = np.array([np.nan if v is None else float(v) for v in doc["theta"]["std_errors"]])
    cov = np.asarray(doc.get("covariance") or np.diag(np.nan_to_num(se, nan=0.0) ** 2), float)
    if cov.shape != (P, P):
        raise InputError(f"covariance has shape {cov.shape}, expected ({P}, {P})", path=path,
                         field="$.covariance", fix="re-run `vpcalib calibrate`")
    det = np.array([d.get("status") == "determined" for d in doc.get("determinability", [])]
                   or [True] * P)
    meas = (doc.get("measurements") or {}).get("document") or {}
    return Calibration(path=path, problem=problem, names=names, theta_hat=theta, cov=cov,
                       std_errors=se, lower=np.asarray(problem.lower), upper=np.asarray(problem.upper),
                       determined=det, fingerprint=calibration_fingerprint(doc), neck=meas.get("neck"))


# ------------------------------------------------------------ log-probability

@jax.jit
def _log_post_plain(theta, problem):
    return jax.vmap(log_posterior, in_axes=(0, None))(theta, problem)


class BatchedLogPosterior:
    """``theta (k, P) ndarray -> (k,) ndarray``: the calibration's log-posterior
    for k walkers in one compiled call, for emcee's ``vectorize=True``.

    The inner minima come from :func:`vpcalib.posterior.density.log_posterior_batch`
    (predictor-corrector from θ̂'s anchor, then Newton, then the core
    minimiser for the chords not yet certified), or with
    ``method="plain"`` from the core minimiser for every chord
    (:func:`vpcalib.calibration.objective.log_posterior`; the benchmark's baseline). Both
    give the same density to ~1e-6.

    With ``chunk``, calls are made in blocks of exactly ``chunk`` walkers (the
    last padded), so emcee's two batch sizes (W at the start, W/2 per
    half-step) share one compiled program. ``n_evals`` counts walker
    evaluations, ``n_newton`` the chords the corrector handed to the Newton
    stage and ``n_fallback`` those that then needed the full minimiser.

    With ``workers`` k > 1, each block is split into k equal parts: one is
    computed here, the others by k-1 helper processes
    (:mod:`vpcalib.sampling.workers`, started on first call), so an evaluation uses k
    cores. Call :meth:`close` (or use it as a context manager) to stop them.
    """

    def __init__(self, problem, chunk: int | None = None, method: str = "near", anchor=None,
                 workers: int = 1):
        if method not in ("near", "plain"):
            raise ValueError(f"method must be 'near' or 'plain', not {method!r}")
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an int >= 1, not {workers!r}")
        if workers > 1 and (chunk is None or chunk % workers):
            raise ValueError(f"workers={workers} needs a chunk that it divides, not {chunk!r}")
        self.problem, self.chunk, self.method, self.workers = problem, chunk, method, workers
        self._anchor = anchor
        self._pool = None
        self.n_evals = 0
        self.n_newton = 0
        self.n_fallback = 0

    @property
    def anchor(self):
        """The corrector's anchor at θ̂ (:func:`vpcalib.posterior.density.sampling_anchor`),
        built on first use: it solves and compiles, so constructing the
        function stays cheap (a sampler can check its inputs first)."""

        if self.method == "near" and self._anchor is None:
            self._anchor = sampling_anchor(self.problem)
        return self._anchor

    def _call(self, block):
        x = jnp.asarray(block)
        if self.method == "plain":
            return np.asarray(_log_post_plain(x, self.problem))
        r = log_posterior_batch(x, self.problem, self.anchor)
        self.n_newton += int(r.n_newton)
        self.n_fallback += int(r.n_fallback)
        return np.asarray(r.value)

    def _call_grad(self, block):
        if self.method == "plain":
            raise ValueError("gradients need method='near' (the fast density)")
        r, g = log_posterior_and_grad_batch(jnp.asarray(block), self.problem, self.anchor)
        self.n_newton += int(r.n_newton)
        self.n_fallback += int(r.n_fallback)
        return np.asarray(r.value), np.asarray(g)

    def _split(self, fn, kind: str, block):
        """``fn(block)``, with the block's parts 1..k-1 on the helpers."""
        if self.workers == 1:
            return fn(block)
        if self._pool is None:
            self._pool = HelperPool(self.workers - 1, BatchedLogPosterior,
                                    (self.problem, None, self.method, self.anchor))
        parts = np.split(block, self.workers)
        self._pool.submit(kind, parts[1:])
        out = [fn(parts[0])]                 # computed here while the helpers compute theirs
        for res, (n_newton, n_fallback) in self._pool.collect():
            out.append(res)
            self.n_newton += n_newton
            self.n_fallback += n_fallback
        return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *out)

    def _blocks(self, fn, kind: str, theta):
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        self.n_evals += theta.shape[0]
        if self.chunk is None:
            return fn(theta)
        out = []
        for s in chunk_starts(theta.shape[0], self.chunk):
            block = theta[s:s + self.chunk]
            k = block.shape[0]
            block = pad_array(block, self.chunk)
            out.append(jax.tree_util.tree_map(lambda a: a[:k], self._split(fn, kind, block)))
        return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *out)

    def __call__(self, theta):
        return self._blocks(self._call, "value", theta)

    def value_and_grad(self, theta):
        """(log-posterior (k,), gradient (k, P)) of walkers ``theta`` (k, P):
        the same density, and its exact gradient by implicit differentiation
        (:func:`vpcalib.posterior.density.log_posterior_and_grad_batch`); 0 outside the
        support."""
        return self._blocks(self._call_grad, "grad", theta)

    def counts(self) -> tuple[int, int]:
        """(n_newton, n_fallback) so far; a helper process reports their growth."""
        return self.n_newton, self.n_fallback

    def close(self) -> None:
        """Stop the helper processes, if any (a later call starts new ones)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def fallback_fraction(self) -> float:
        """Chords re-solved by the full minimiser, per chord evaluated."""
        n = self.n_evals * self.problem.n_photos
        return self.n_fallback / n if n else 0.0

    @property
    def newton_fraction(self) -> float:
        """Chords the corrector left to the Newton stage, per chord evaluated."""
        n = self.n_evals * self.problem.n_photos
        return self.n_newton / n if n else 0.0


def batched_log_posterior(problem, chunk: int | None = None, method: str = "near",
                          anchor=None, workers: int = 1) -> BatchedLogPosterior:
    """The batched log-posterior (see :class:`BatchedLogPosterior`)."""
    return BatchedLogPosterior(problem, chunk, method, anchor, workers)


def single_log_posterior(problem, method: str = "near", anchor=None):
    """``theta (P,) -> float``: the same density, one walker per call (emcee's
    ``vectorize=False`` way; the benchmark's baseline)."""
    f = BatchedLogPosterior(problem, None, method, anchor)

    def one(theta):
        return float(f(np.asarray(theta, dtype=float)[None])[0])

    return one


# ------------------------------------------------------------------ walkers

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


# ----------------------------------------------------------------- sampling

def check_same_calibration(meta: dict, calib: Calibration, chain_path) -> None:
    """InputError unless a chain's metadata names this calibration."""
    fp = (meta.get("calibration") or {}).get("fingerprint")
    if fp != calib.fingerprint:
        was = (meta.get("calibration") or {}).get("path", "?")
        raise InputError(f"this chain was sampled from another calibration ({was}, fingerprint {fp}; "
                         f"{calib.path} has {calib.fingerprint})", path=str(chain_path),
                         field="/vpcalib@json.calibration",
                         fix="use the calibration that made the chain, or sample again without --resume")


def sample_posterior(calib: Calibration, out, settings: SamplerSettings, *, n_walkers: int | None = None,
                     resume: bool = False, init_scale: float = 1.0, on_step=None, move: str = "hmc",
                     laplace_weight: float = DEFAULT_LAPLACE_WEIGHT, warmup=None,
                     on_warmup_step=None, workers: int | str = 1) -> ChainReport:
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
    for a bit-identical continuation.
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
            "determined": calib.determined.tolist(), "init_scale": init_scale,
            "move": move, "laplace_weight": laplace_weight}
    p0 = initial_walkers(calib.theta_hat, calib.cov, calib.lower, calib.upper, W, settings.seed,
                         init_scale, calib.std_errors)
    ad = wset = None
    if move == "hmc":
        stored = meta_in.get("warmup")
        if stored is not None:              # a resumed run keeps its own warm-up
            wset = WarmupSettings.from_json(stored["settings"])
            ad = Adaptation.from_json(stored["adaptation"])
        else:
            wset = WarmupSettings() if warmup is None else warmup
            if n_stored:                    # a chain from before warm-ups: the Laplace move it used
                wset = WarmupSettings(windows=())
            step0 = 0.4
            ad = Adaptation(centre=np.asarray(calib.theta_hat, float), chol=chol, step_size=step0,
                            n_leapfrog=n_leapfrog_for(step0, wset.trajectory), coords=p0)
        p0 = ad.coords
    # HMC: one log-posterior, anchored at θ̂, for the warm-up and the chain:
    # the corrector from an anchor elsewhere can certify another local minimum
    # of a chord's energy than the reference density's (tests showed it 1.5
    # Laplace sd out), so the anchor does not move
    chunk = W if move == "hmc" else W // 2
    n_proc = resolve_workers(workers, chunk)
    with batched_log_posterior(calib.problem, chunk=chunk, workers=n_proc) as log_prob:
        if not n_stored:
            _refuse_dead_start(log_prob(p0), calib)    # compiles here, outside the sampler's timing
        has_file = bool(meta_in)                       # a resumed file already has its groups
        report_extra = {"workers": n_proc}
        if move == "hmc":
            log_prob.value_and_grad(p0)
            if len(ad.windows) < len(wset.windows):
                if not has_file:
                    _empty_chain_file(out, W, P)
                    has_file = True
                ad, stopped = _warm_up_stage(log_prob, ad, wset, chol, calib, out, meta, settings, on_warmup_step)
                if stopped is not None:
                    return stopped
            report_extra.update(warmup_steps=ad.n_steps, warmup_s=ad.wall_s)
            meta["warmup"] = {"settings": wset.to_json(), "adaptation": ad.to_json(), "complete": True}
            moves = [(HMCMove(log_prob.value_and_grad, ad.centre, ad.chol, ad.step_size, ad.n_leapfrog), 1.0)]
            p0 = ad.coords
        else:
            moves = default_moves(calib.theta_hat, chol, laplace_weight)
        rep = run_chain(log_prob, p0, out, settings, names=calib.names,
                        resume=resume or has_file, metadata=meta,
                        check_metadata=lambda m: check_same_calibration(m, calib, out), on_step=on_step,
                        moves=moves)
    return dataclasses.replace(rep, extra={**rep.extra, **report_extra})


def _warm_up_stage(log_prob, ad, wset, chol, calib: Calibration, out, meta: dict, settings: SamplerSettings,
                   on_step):
    """Run the rest of the HMC warm-up, checkpointing each window into the
    chain file's metadata. Returns (adaptation, None), or (adaptation, the
    report of a run interrupted during the warm-up)."""

    def checkpoint(a):
        write_metadata(out, {**meta, "names": list(calib.names), "warmup": {
            "settings": wset.to_json(), "adaptation": a.to_json(),
            "complete": len(a.windows) == len(wset.windows)}})

    checkpoint(ad)
    with _deferred_interrupts() as flag:
        ad, done = warm_up(log_prob, ad, chol, wset, calib.lower, calib.upper, seed=settings.seed,
                           on_window=checkpoint, on_step=on_step, stop=lambda: flag["sig"] is not None,
                           progress=settings.progress)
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


def _refuse_dead_start(lp0, calib: Calibration) -> None:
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


# ---------------------------------------------------------------- summaries

def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def summarize_chain(path, *, discard: int | None = None, thin: int | None = None,
                    n_draws: int = SUMMARY_DRAWS, seed: int = 0) -> dict:
    """The posterior summary document of a chain file (posterior_summary schema).

    Per parameter: median, mean, sd, 5/95, 16/84 (68 %) and 2.5/97.5 (95 %)
    quantiles, τ; convergence state and message; up to ``n_draws`` thinned
    draws (chosen evenly with ``seed``) for predictive tables.
    """

    meta = read_metadata(path)
    chain, _ = read_chain(path)
    names = list(meta["names"])
    if chain.shape[0] < 2:
        raise InputError(f"the chain holds {chain.shape[0]} step(s); nothing to summarise",
                         path=str(path), field="/mcmc/chain", fix="run `vpcalib sample` (longer)")
    st = meta.get("settings", {})
    tau_factor = float(st.get("tau_factor", 50.0))
    ce = int(st.get("check_every", 100))
    prev = autocorr_time(chain[:chain.shape[0] - ce]) if chain.shape[0] > ce + 4 else None
    ok, tau, msg = convergence(chain, tau_factor, prev)
    draws, discard, thin = flat_draws(chain, tau if np.all(np.isfinite(tau)) else None,
                                      discard=discard, thin=thin)
    if draws.shape[0] < 2:
        raise InputError(f"after discarding {discard} and thinning by {thin}, {draws.shape[0]} draw(s) remain",
                         path=str(path), fix="use a longer chain or smaller --discard/--thin")

    acc = float(np.mean(acceptance_from_chain(chain)))
    q = np.quantile(draws, [0.025, 0.05, 0.16, 0.5, 0.84, 0.95, 0.975], axis=0)
    hat = meta.get("theta_hat") or [None] * len(names)
    lstd = meta.get("laplace_std") or [None] * len(names)
    params = []
    for k, n in enumerate(names):
        e = {"name": n, "median": float(q[3, k]), "mean": float(draws[:, k].mean()),
             "std": float(draws[:, k].std(ddof=1)), "q025": float(q[0, k]), "q05": float(q[1, k]),
             "q16": float(q[2, k]), "q84": float(q[4, k]), "q95": float(q[5, k]), "q975": float(q[6, k]),
             "tau": _num(tau[k])}
        if hat[k] is not None:
            e["theta_hat"] = float(hat[k])
        e["laplace_std"] = _num(lstd[k])
        params.append(e)
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(draws.shape[0], size=min(n_draws, draws.shape[0]), replace=False))
    corr = np.corrcoef(draws.T) if len(names) > 1 else np.ones((1, 1))
    tau_max = _num(np.max(tau)) if np.all(np.isfinite(tau)) else None
    return {
        "format": SUMMARY_FORMAT, "version": 1, "vpcalib_version": __version__,
        "chain": {"path": os.path.abspath(str(path)), "n_steps": int(chain.shape[0]),
                  "n_walkers": int(chain.shape[1]), "discard": int(discard), "thin": int(thin),
                  "n_draws": int(draws.shape[0])},
        "calibration": dict(meta.get("calibration") or {"path": "", "fingerprint": ""}),
        "names": names,
        "convergence": {"converged": bool(ok), "message": msg, "tau_factor": tau_factor,
                        "tau_max": tau_max,
                        "length_in_tau": None if tau_max is None else float(chain.shape[0] / tau_max),
                        "acceptance": _num(acc)},
        "parameters": params,
        "correlation": np.nan_to_num(corr).round(6).tolist(),
        "draws": draws[pick].tolist(),
    }


def format_summary(doc: dict, max_lines: int = 40) -> str:
    """Readable lines: convergence statement, then one line per parameter."""
    c = doc["convergence"]
    lines = [c["message"],
             f"{doc['chain']['n_steps']} steps x {doc['chain']['n_walkers']} walkers, acceptance "
             f"{c['acceptance']:.2f}; burn-in {doc['chain']['discard']}, thin {doc['chain']['thin']}, "
             f"{doc['chain']['n_draws']} draws",
             f"  {'parameter':32s} {'median':>9s} {'68% interval':>21s} {'95% interval':>21s} {'tau':>6s}"]
    for e in doc["parameters"][:max_lines]:
        tau = "-" if e["tau"] is None else f"{e['tau']:.0f}"
        lines.append(f"  {e['name']:32s} {e['median']:9.4g} [{e['q16']:9.4g},{e['q84']:9.4g}] "
                     f"[{e['q025']:9.4g},{e['q975']:9.4g}] {tau:>6s}")
    if len(doc["parameters"]) > max_lines:
        lines.append(f"  ... {len(doc['parameters']) - max_lines} more in the file")
    return "\n".join(lines)


# -------------------------------------------------------------------- draws

@dataclass(frozen=True)
class PosteriorDraws:
    """θ draws with the calibration that interprets them.

    Attributes
    ----------
    theta : (M, P) ndarray
    median : (P,) ndarray      per-parameter posterior median
    calib : Calibration
    source : str               the .h5 or summary file
    converged : bool
    message : str
    """

    theta: np.ndarray
    median: np.ndarray
    calib: Calibration
    source: str
    converged: bool
    message: str


def _calibration_for(meta_cal: dict, source: str) -> Calibration:
    path = (meta_cal or {}).get("path", "")
    if not path or not Path(path).exists():
        raise InputError(f"the calibration this posterior was sampled from ({path or 'unknown'}) is not there",
                         path=source, field="calibration.path",
                         fix="put the calibration.json back at that path (or sample again)")
    calib = load_calibration(path)
    if calib.fingerprint != meta_cal.get("fingerprint"):
        raise InputError(f"{path} is not the calibration this posterior was sampled from "
                         f"(fingerprint {calib.fingerprint}, posterior expects {meta_cal.get('fingerprint')})",
                         path=source, field="calibration.fingerprint",
                         fix="restore that calibration, or run `vpcalib sample` again for this one")
    return calib


def load_draws(source, n_draws: int = SUMMARY_DRAWS, seed: int = 0) -> PosteriorDraws:
    """Posterior draws from a chain (.h5) or a summary (.json), checked against
    the calibration they came from."""
    source = str(source)
    if source.endswith(".json"):
        doc = read_json(source, "posterior_summary")
    else:
        doc = summarize_chain(source, n_draws=n_draws, seed=seed)
    calib = _calibration_for(doc["calibration"], source)
    if list(doc["names"]) != list(calib.names):
        raise InputError("posterior parameters differ from the calibration's θ names", path=source,
                         field="$.names", fix="sample again from this calibration")
    theta = np.asarray(doc["draws"], float)
    if theta.ndim != 2 or theta.shape[1] != len(calib.names):
        raise InputError(f"draws have shape {theta.shape}, expected (M, {len(calib.names)})", path=source,
                         field="$.draws", fix="re-run `vpcalib summarize`")
    med = np.array([e["median"] for e in doc["parameters"]])
    return PosteriorDraws(theta=theta[:n_draws], median=med, calib=calib, source=source,
                          converged=bool(doc["convergence"]["converged"]),
                          message=doc["convergence"]["message"])


def interval_coverage(lo, hi, truth) -> np.ndarray:
    """Boolean (…) array: truth inside [lo, hi] (elementwise)."""
    truth = np.asarray(truth)
    return (np.asarray(lo) <= truth) & (truth <= np.asarray(hi))


def chain_length_needed(tau, tau_factor: float = 50.0) -> int:
    """Steps needed for a chain to be ``tau_factor`` τ long (max over parameters)."""
    return int(math.ceil(tau_factor * float(np.nanmax(tau))))


# ------------------------------------------------------- synthetic players

#: A small sharing pattern (3 parameters: log-factors of alpha, beta and the
#: palm prior, one each for the hand) for tests and demonstrations.
SMALL_SHARING = {"a0": "fixed", "alpha": "hand", "beta": "hand", "gamma": "fixed", "eta": "fixed",
                 "palm_kappa": "hand", "palm_offset": "fixed"}


@dataclass(frozen=True)
class SyntheticCalibration:
    """A synthetic player calibrated by :func:`vpcalib.calibration.outer.fit`.

    Attributes
    ----------
    fit : vpcalib.calibration.outer.FitResult      θ̂, Laplace covariance, problem at θ̂
    theta_true : (P,) ndarray              the player's θ in the problem's layout
    measurements : dict                    the synthetic measurements document
    holdout : list of int                  photo indices not fitted
    """

    fit: object
    theta_true: np.ndarray
    measurements: dict
    holdout: list


def synthetic_calibration(player, fit_ids, holdout_ids=(), *, sharing=None, noise_deg: float = 1.5,
                          seed: int = 0, chords="builtin") -> SyntheticCalibration:
    """Measure a synthetic player on chords ``fit_ids`` + ``holdout_ids`` and calibrate.

    The player's parameters are first projected on the problem's layout
    (θ_true = pack(params), params_true = unpack(θ_true)), so the truth lies
    inside the model (sharing and gauge) and coverage can be checked against it.
    Measurements come from the calibration stage's generator
    (:func:`vpcalib.calibration.synthetic.synthetic_measurements`).
    """

    lib = load_library(chords)
    ids = list(fit_ids) + list(holdout_ids)
    pos = select(lib, ids)
    cfg = cal.make_config({"sharing": dict(sharing or SMALL_SHARING)})
    hold = list(range(len(fit_ids), len(ids)))
    # the layout (θ names, selection) comes from a problem of the same chords
    meas0 = cal.synthetic_measurements(player, pos, noise_deg=noise_deg, seed=seed)
    prob0 = cal.build_problem(meas0, cfg, exclude=hold)
    theta_true = np.clip(cal.pack_theta(player.params, prob0), np.asarray(prob0.lower), np.asarray(prob0.upper))
    truth = Player(player.name, player.hand_length_mm, player.hand,
                   prob0.unpack(jnp.asarray(theta_true)))
    meas = cal.synthetic_measurements(truth, pos, noise_deg=noise_deg, seed=seed)
    prob = cal.build_problem(meas, cfg, exclude=hold)
    return SyntheticCalibration(fit=cal.fit(prob), theta_true=theta_true, measurements=meas, holdout=hold)
