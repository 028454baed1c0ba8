"""A resumable emcee run over any batched log-probability.

Generic layer of the uncertainty stage (DESIGN §6): it knows nothing about
hands. Give it a function ``log_prob(theta (W, P)) -> (W,)`` (a jitted,
vmapped JAX function, called once per half-ensemble: emcee's
``vectorize=True``), starting walkers ``p0 (W, P)`` and an HDF5 path.

* Chains are persisted with emcee's :class:`~emcee.backends.HDFBackend`
  (group ``"mcmc"``): every step, with the sampler's random state, is saved as
  it is taken, so a run stopped at any point resumes with ``resume=True``
  exactly where it stopped: the resumed chain equals the uninterrupted one.
* ``max_steps`` is the *total* step budget of the file, not an increment: a
  resumed run stops at the same step an uninterrupted run would.
* Convergence is checked every ``check_every`` steps (at absolute step
  counts, so a resumed run checks at the same points) with the integrated
  autocorrelation time τ: converged when the chain is at least
  ``tau_factor`` τ long for every parameter and every parameter's τ changed
  by less than ``tau_rtol`` × the largest τ since the previous check.
* SIGINT (Ctrl-C) and SIGTERM are deferred to the end of the current step, so
  an interrupt never tears a step; SIGKILL loses at most the step being taken
  (emcee writes the step count last).

A second group ``"vpcalib"`` in the same file holds the run's metadata
(:func:`write_metadata`): format, parameter names, and whatever the caller
adds (e.g. the calibration's fingerprint).
"""
from __future__ import annotations

import json
import math
import signal
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.sampling.moves import HMCMove

CHAIN_FORMAT = "vpcalib.posterior_chain"
CHAIN_VERSION = 1
MCMC_GROUP = "mcmc"
META_GROUP = "vpcalib"


@dataclass(frozen=True)
class SamplerSettings:
    """How long and how to sample.

    Attributes
    ----------
    max_steps : int
        Total step budget of the chain file (a resumed run counts the steps
        already stored).
    check_every : int
        Steps between autocorrelation checks (and progress lines when stderr
        is not a terminal).
    tau_factor : float
        Converged when the chain is at least ``tau_factor`` x τ long.
    tau_rtol : float
        ... and every τ moved by less than this fraction of the largest τ
        since the previous check.
    min_steps : int
        Never stop for convergence before this many steps.
    seed : int
        Seeds emcee's random generator on a fresh run (a resumed run
        continues the stored generator state).
    progress : bool
        Show a progress bar (tqdm) on stderr.
    max_wall_s : float, optional
        Also stop (as a budget stop) after this many seconds of sampling.
    """

    max_steps: int = 5000
    check_every: int = 100
    tau_factor: float = 50.0
    tau_rtol: float = 0.1
    min_steps: int = 0
    seed: int = 0
    progress: bool = True
    max_wall_s: float | None = None


@dataclass(frozen=True)
class ChainReport:
    """Where a chain stands after a run (or when read back).

    Attributes
    ----------
    path : str
    n_steps : int
        Steps stored in the file.
    n_walkers, n_params : int
    names : tuple of str
        Parameter names, length ``n_params``.
    tau : (P,) ndarray
        Integrated autocorrelation time per parameter, in steps (estimate;
        ``nan`` where the chain is too short to estimate it at all).
    acceptance : float
        Mean acceptance fraction over walkers and steps (from the chain
        itself: a walker's step is accepted iff its position changed).
    converged : bool
        The chain is >= ``tau_factor`` τ long for every parameter (and τ
        was stable at the last check).
    message : str
        A plain sentence saying whether and why (not) converged.
    stopped_by : str
        ``"converged"``, ``"budget"``, ``"interrupted"`` or ``"read"``.
    steps_this_run : int
    wall_s : float
        Wall time of this run (0 when read back).
    n_logprob_evals : int
        Log-probability evaluations (walker positions) in this run.
    """

    path: str
    n_steps: int
    n_walkers: int
    n_params: int
    names: tuple
    tau: np.ndarray
    acceptance: float
    converged: bool
    message: str
    stopped_by: str = "read"
    steps_this_run: int = 0
    wall_s: float = 0.0
    n_logprob_evals: int = 0
    tau_factor: float = 50.0
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------- reading

def _h5py():
    import h5py

    return h5py


def open_chain(path, mode: str = "r"):
    """Open a chain file with h5py; a missing, truncated or non-HDF5 file is
    an :class:`InputError`."""
    h5py = _h5py()
    p = Path(path)
    if not p.exists():
        raise InputError("file not found", path=str(p), fix="check the path")
    try:
        return h5py.File(p, mode)
    except OSError as e:
        why = "truncated" if "truncated" in str(e).lower() else "not a readable HDF5 file"
        raise InputError(f"{why} ({str(e).splitlines()[0][:120]})", path=str(p),
                         fix="re-run `vpcalib sample` to write it again (or restore a full copy)") from None


def read_metadata(path) -> dict:
    """The ``vpcalib`` metadata of a chain file (format checked)."""
    with open_chain(path) as f:
        if META_GROUP not in f or MCMC_GROUP not in f:
            raise InputError("not a vpcalib posterior chain (no 'vpcalib'/'mcmc' groups)",
                             path=str(path), fix="give a file written by `vpcalib sample`")
        raw = f[META_GROUP].attrs.get("json")
        if raw is None:
            raise InputError("chain metadata missing", path=str(path), field="/vpcalib@json",
                             fix="re-run `vpcalib sample`")
        meta = json.loads(raw)
    if meta.get("format") != CHAIN_FORMAT or meta.get("version") != CHAIN_VERSION:
        raise InputError(f"format {meta.get('format')!r} version {meta.get('version')!r} is not "
                         f"{CHAIN_FORMAT!r} version {CHAIN_VERSION}", path=str(path),
                         field="/vpcalib@json", fix="re-run `vpcalib sample`")
    return meta


def write_metadata(path, meta: dict) -> None:
    """Store ``meta`` (JSON-able; ``format``/``version`` added) in the file."""
    h5py = _h5py()
    doc = {"format": CHAIN_FORMAT, "version": CHAIN_VERSION, **meta}
    with h5py.File(path, "a") as f:
        g = f.require_group(META_GROUP)
        g.attrs["json"] = json.dumps(doc)


def read_chain(path) -> tuple[np.ndarray, np.ndarray]:
    """The stored chain (N, W, P) and log-probabilities (N, W), first N steps.

    Raises InputError for a file with no readable chain (truncated data).
    """
    with open_chain(path) as f:
        if MCMC_GROUP not in f:
            raise InputError("no chain stored", path=str(path), field="/mcmc",
                             fix="run `vpcalib sample` first")
        g = f[MCMC_GROUP]
        try:
            n = int(g.attrs["iteration"])
            chain = np.asarray(g["chain"][:n])
            lp = np.asarray(g["log_prob"][:n])
        except (KeyError, OSError, ValueError) as e:
            raise InputError(f"chain unreadable ({e})", path=str(path), field="/mcmc/chain",
                             fix="the file is damaged; re-run `vpcalib sample`") from None
    if chain.shape[0] != n:
        raise InputError(f"chain holds {chain.shape[0]} steps but the file says {n}",
                         path=str(path), field="/mcmc@iteration", fix="the file is damaged; re-run")
    return chain, lp


# ------------------------------------------------------------- diagnostics

def acceptance_from_chain(chain: np.ndarray) -> np.ndarray:
    """Acceptance fraction per walker (W,), from positions alone.

    A stretch-move step is accepted iff the walker moved (a proposal equals
    the old position with probability 0), so this is exact and survives a
    killed run, unlike a separately stored counter.
    """
    if chain.shape[0] < 2:
        return np.full(chain.shape[1], np.nan)
    moved = np.any(chain[1:] != chain[:-1], axis=-1)
    return moved.mean(axis=0)


def autocorr_time(chain: np.ndarray) -> np.ndarray:
    """Integrated autocorrelation time (P,) in steps (emcee's estimator).

    ``tol=0``: always an estimate, even on a short chain; whether it can be
    trusted is the caller's test (chain >= 50 τ).
    """
    import emcee

    if chain.shape[0] < 4:
        return np.full(chain.shape[2], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(emcee.autocorr.integrated_time(chain, tol=0, quiet=True), dtype=float)


def tau_history(chain: np.ndarray, n_points: int = 12, min_steps: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """τ estimated on growing prefixes of the chain: (lengths (K,), tau (K, P))."""
    n = chain.shape[0]
    if n < min_steps:
        return np.zeros(0, int), np.zeros((0, chain.shape[2]))
    lengths = np.unique(np.geomspace(min_steps, n, n_points).astype(int))
    return lengths, np.stack([autocorr_time(chain[:k]) for k in lengths])


def tau_moved(tau, tau_prev) -> float:
    """How far τ moved since the previous check, as a fraction of the largest τ.

    Parameters
    ----------
    tau, tau_prev : (P,) float   τ now and at the previous check (steps), finite, > 0

    Returns
    -------
    float: max_k |τ_k − τ_prev,k| / max_k τ_k (the rule of :func:`convergence`).
    """
    tau, tau_prev = np.asarray(tau, float), np.asarray(tau_prev, float)
    if tau.shape != tau_prev.shape or tau.ndim != 1 or tau.size == 0:
        raise ValueError(f"tau and tau_prev must be (P,) alike, got {tau.shape} and {tau_prev.shape}")
    return float(np.max(np.abs(tau - tau_prev)) / np.max(tau))


def convergence(chain: np.ndarray, tau_factor: float = 50.0, tau_prev=None,
                tau_rtol: float = 0.1) -> tuple[bool, np.ndarray, str]:
    """(converged, tau (P,), message) for a chain (N, W, P).

    Converged needs the chain to be ``tau_factor`` τ long *and* τ to agree
    with ``tau_prev``, the estimate from the chain at the previous check: a
    short chain can underestimate τ and then look long enough, so with no
    previous estimate it is not converged yet. τ agrees when every
    parameter's τ moved by less than ``tau_rtol`` × the *largest* τ (steps):
    the largest τ sets the length the chain needs, and a parameter whose τ
    moves by less than that cannot move it by more than ``tau_rtol``; judged
    relative to its own τ instead, a parameter of τ ≈ 1.5 trips the rule on
    noise (0.15 steps).
    """
    n = chain.shape[0]
    tau = autocorr_time(chain)
    if not np.all(np.isfinite(tau)):
        return False, tau, f"NOT converged: {n} steps are too few to estimate the autocorrelation time"
    need = int(math.ceil(tau_factor * float(np.max(tau))))
    if n < need:
        return False, tau, (f"NOT converged: chain is {n} steps, {n / np.max(tau):.1f} τ long; "
                            f"needs >= {tau_factor:g} τ = {need} steps (max τ {np.max(tau):.1f}); "
                            f"treat intervals as rough")
    if tau_prev is None or not np.all(np.isfinite(tau_prev)):
        return False, tau, (f"NOT converged yet: chain is {n / np.max(tau):.0f} τ long, but τ needs a "
                            f"second check to show it is stable")
    rel = tau_moved(tau, tau_prev)
    if rel > tau_rtol:
        return False, tau, (f"NOT converged: τ still moving ({100 * rel:.0f} % of the largest τ since "
                            f"last check, needs < {100 * tau_rtol:.0f} %)")
    return True, tau, (f"converged: chain is {n} steps = {n / np.max(tau):.0f} τ "
                       f"(>= {tau_factor:g} τ, max τ {np.max(tau):.1f} steps)")


def report_from_file(path, tau_factor: float = 50.0, check_every: int | None = None) -> ChainReport:
    """A :class:`ChainReport` for a stored chain (no sampling)."""
    meta = read_metadata(path)
    chain, _ = read_chain(path)
    names = tuple(meta.get("names") or [f"p{i}" for i in range(chain.shape[2])])
    check_every = check_every or int(meta.get("settings", {}).get("check_every", 100))
    prev = None
    if chain.shape[0] > check_every:
        prev = autocorr_time(chain[:chain.shape[0] - check_every])
    ok, tau, msg = convergence(chain, tau_factor, prev) if chain.shape[0] else (
        False, np.full(len(names), np.nan), "NOT converged: the chain is empty")
    acc = acceptance_from_chain(chain) if chain.shape[0] else np.full(1, np.nan)
    return ChainReport(path=str(path), n_steps=int(chain.shape[0]), n_walkers=int(chain.shape[1]),
                       n_params=int(chain.shape[2]), names=names, tau=tau,
                       acceptance=float(np.nanmean(acc)) if np.any(np.isfinite(acc)) else float("nan"),
                       converged=ok, message=msg, tau_factor=tau_factor)


# ---------------------------------------------------------------- sampling

@contextmanager
def _deferred_interrupts():
    """Turn SIGINT/SIGTERM into a flag read between steps (main thread only)."""
    flag = {"sig": None}
    handlers = {}

    def handler(signum, frame):
        if flag["sig"] is not None:  # second Ctrl-C: give up waiting
            raise KeyboardInterrupt
        flag["sig"] = signum

    import threading

    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            handlers[s] = signal.signal(s, handler)
    try:
        yield flag
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


def _safe_log_prob(log_prob: Callable, counter: list):
    # emcee refuses NaN; a NaN log-probability (a failed inner solve) is
    # treated as zero probability and counted.
    def f(theta):
        v = np.asarray(log_prob(np.asarray(theta, dtype=float)), dtype=float).reshape(-1)
        counter[0] += v.shape[0]
        bad = ~np.isfinite(v) & ~(v == -np.inf)
        if np.any(bad):
            counter[1] += int(bad.sum())
            v = np.where(bad, -np.inf, v)
        return v

    return f


class _Progress:
    """tqdm bar on a terminal; a plain line per check otherwise."""

    def __init__(self, enabled: bool, total: int, initial: int, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.bar = None
        self.total = total
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, file=self.stream, unit="step",
                            dynamic_ncols=True, desc="sample")

    def step(self, n: int, acc: float, tau_max: float):
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(f"acc {acc:.2f}, τ≈{tau_max:.1f}", refresh=False)

    def check(self, n: int, acc: float, tau_max: float, msg: str):
        if self.enabled and not self.tty:
            self.stream.write(f"sample: step {n}/{self.total}, acceptance {acc:.2f}, "
                              f"max τ {tau_max:.1f}: {msg}\n")
            self.stream.flush()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def min_walkers(n_params: int, moves=None) -> int:
    """Fewest walkers the moves need: 2 P for emcee's ensemble moves (stretch,
    DE: a walker moves within the span of the others), 2 when every move is a
    single-walker move (Metropolis-Hastings, HMC: each walker is its own chain)."""
    from emcee.moves import MHMove

    ms = _move_objects(moves)
    return 2 if ms and all(isinstance(m, (MHMove, HMCMove)) for m in ms) else 2 * n_params


def _move_objects(moves) -> list:
    """The move objects of emcee's ``moves`` argument (None, a move, or a
    list of moves or (move, weight) pairs); [] for None (the stretch move)."""
    if moves is None:
        return []
    items = moves if isinstance(moves, (list, tuple)) else [moves]
    return [m[0] if isinstance(m, tuple) else m for m in items]


def run_chain(log_prob: Callable, p0: np.ndarray, path, settings: SamplerSettings = SamplerSettings(),
              *, names=None, resume: bool = False, metadata: dict | None = None,
              check_metadata: Callable[[dict], None] | None = None,
              on_step: Callable[[int], None] | None = None, moves=None) -> ChainReport:
    """Run (or resume) an emcee ensemble with a batched log-probability.

    Parameters
    ----------
    log_prob : callable
        ``theta (k, P) float64 -> (k,)`` log-probabilities; ``-inf`` outside
        the support. Called with k = W (initial state) and k = W/2 (each
        half-step of the stretch move, or W for a Metropolis-Hastings move).
    p0 : (W, P) ndarray
        Starting walkers (ignored on resume). W even, W >= :func:`min_walkers`.
    path : path-like
        HDF5 chain file. A fresh run replaces it; ``resume=True`` continues it.
    settings : SamplerSettings
    names : sequence of str, optional
        Parameter names (stored in the metadata).
    resume : bool
        Continue the stored chain (its metadata is passed to
        ``check_metadata`` first, which raises InputError on a mismatch).
    metadata : dict, optional
        Extra JSON-able metadata stored with a fresh chain.
    on_step : callable, optional
        Called with the stored step count after every step.
    moves : emcee moves, optional
        Passed to :class:`emcee.EnsembleSampler` (default: the stretch move);
        see :mod:`vpcalib.sampling.moves`.

    Returns
    -------
    ChainReport
    """
    import emcee

    path = Path(path)
    p0 = np.asarray(p0, dtype=float)
    if p0.ndim != 2:
        raise ValueError(f"p0 must be (walkers, params), got shape {p0.shape}")
    n_walkers, n_params = p0.shape
    # independent MH chains need no linearly independent ensemble (W may be < P)
    min_w = min_walkers(n_params, moves)
    if n_walkers % 2 or n_walkers < min_w:
        raise ValueError(f"need an even number of walkers >= {min_w} for {n_params} parameters "
                         f"with these moves, got {n_walkers}")
    names = tuple(names) if names is not None else tuple(f"p{i}" for i in range(n_params))
    if len(names) != n_params:
        raise ValueError(f"{len(names)} names for {n_params} parameters")

    start_chain = np.zeros((0, n_walkers, n_params))
    if resume and path.exists():
        meta = read_metadata(path)
        if check_metadata is not None:
            check_metadata(meta)
        if list(meta.get("names", [])) != list(names):
            raise InputError("the stored chain has other parameters than this run", path=str(path),
                             field="/vpcalib@json.names",
                             fix="resume with the calibration that started it, or drop --resume")
        start_chain, _ = read_chain(path)
        if start_chain.shape[0] and start_chain.shape[1:] != (n_walkers, n_params):
            raise InputError(f"stored chain has {start_chain.shape[1]} walkers x "
                             f"{start_chain.shape[2]} parameters, this run {n_walkers} x {n_params}",
                             path=str(path), field="/mcmc/chain",
                             fix="resume with the same --walkers, or drop --resume")
    fresh = start_chain.shape[0] == 0
    if fresh:
        if path.exists():
            path.unlink()
        path.parent.mkdir(parents=True, exist_ok=True)
        write_metadata(path, {"names": list(names), "settings": {
            "seed": settings.seed, "n_walkers": n_walkers, "check_every": settings.check_every,
            "tau_factor": settings.tau_factor}, **(metadata or {})})

    backend = emcee.backends.HDFBackend(str(path), name=MCMC_GROUP)
    if fresh:
        backend.reset(n_walkers, n_params)
    counter = [0, 0]
    # moves that evaluate the density themselves (HMC) count their own calls
    own_evals = lambda: sum(getattr(m, "n_evals", 0) for m in _move_objects(moves))  # noqa: E731
    own0 = own_evals()
    sampler = emcee.EnsembleSampler(n_walkers, n_params, _safe_log_prob(log_prob, counter),
                                    vectorize=True, backend=backend, moves=moves)
    if fresh:
        init = emcee.State(p0, random_state=np.random.RandomState(settings.seed).get_state())
    else:
        init = backend.get_last_sample()

    ce = settings.check_every
    chain_parts = [start_chain]
    n_done = start_chain.shape[0]
    todo = max(0, settings.max_steps - n_done)
    # Checks happen at absolute multiples of check_every, each comparing τ with
    # the previous check's, so a resumed run decides exactly as an
    # uninterrupted one would.
    last_check = (n_done // ce) * ce
    prev_tau = autocorr_time(start_chain[:last_check - ce]) if last_check - ce >= 4 else None
    tau = autocorr_time(start_chain) if n_done >= 4 else np.full(n_params, np.nan)
    ok, msg = False, "NOT converged: no steps taken"
    if n_done and n_done == last_check:
        ok, tau, msg = convergence(start_chain, settings.tau_factor, prev_tau, settings.tau_rtol)
        ok = ok and n_done >= settings.min_steps
    if last_check >= 4:
        prev_tau = autocorr_time(start_chain[:last_check])
    stopped = "converged" if ok else "budget"
    t0 = time.perf_counter()
    steps_run = 0
    n_acc_recent = np.zeros(n_walkers)
    bar = _Progress(settings.progress, settings.max_steps, n_done)
    last = start_chain[-1] if n_done else p0
    try:
        with _deferred_interrupts() as flag:
            if todo and not ok:
                for state in sampler.sample(init, iterations=todo, store=True,
                                            skip_initial_state_check=not fresh or min_w == 2):
                    coords = np.array(state.coords)
                    chain_parts.append(coords[None])
                    n_acc_recent += np.any(coords != last, axis=-1)
                    last = coords
                    n_done += 1
                    steps_run += 1
                    acc = float(np.mean(n_acc_recent) / steps_run)
                    if on_step is not None:
                        on_step(n_done)
                    if n_done % ce == 0:
                        chain = np.concatenate(chain_parts)
                        chain_parts = [chain]
                        ok, tau, msg = convergence(chain, settings.tau_factor, prev_tau, settings.tau_rtol)
                        ok = ok and n_done >= settings.min_steps
                        prev_tau = tau
                        bar.check(n_done, acc, float(np.nanmax(tau)) if np.any(np.isfinite(tau)) else np.nan, msg)
                        if ok:
                            stopped = "converged"
                            break
                    bar.step(n_done, acc, float(np.nanmax(tau)) if np.any(np.isfinite(tau)) else float("nan"))
                    if flag["sig"] is not None:
                        stopped = "interrupted"
                        break
                    if settings.max_wall_s is not None and time.perf_counter() - t0 > settings.max_wall_s:
                        break
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    chain = np.concatenate(chain_parts)
    if stopped != "converged":
        prev = autocorr_time(chain[:-settings.check_every]) if chain.shape[0] > settings.check_every else None
        ok, tau, msg = convergence(chain, settings.tau_factor, prev, settings.tau_rtol) if chain.shape[0] \
            else (False, tau, msg)
        ok = False if stopped == "interrupted" else ok and n_done >= settings.min_steps
        if stopped == "interrupted":
            msg = (f"interrupted after {n_done} steps; continue with --resume. " + msg)
        elif not ok:
            msg = (f"step budget ({settings.max_steps}) used up. " if n_done >= settings.max_steps
                   else f"time budget ({settings.max_wall_s:g} s) used up after {n_done} steps. ") + msg
        else:
            stopped = "converged"
    accf = acceptance_from_chain(chain)
    return ChainReport(path=str(path), n_steps=int(chain.shape[0]), n_walkers=n_walkers,
                       n_params=n_params, names=names, tau=tau,
                       acceptance=float(np.nanmean(accf)) if chain.shape[0] > 1 else float("nan"),
                       converged=bool(ok), message=msg, stopped_by=stopped, steps_this_run=steps_run,
                       wall_s=wall, n_logprob_evals=counter[0] + own_evals() - own0,
                       tau_factor=settings.tau_factor, extra={"nan_log_prob": counter[1]})


def flat_draws(chain: np.ndarray, tau: np.ndarray | None = None, *, discard: int | None = None,
               thin: int | None = None) -> tuple[np.ndarray, int, int]:
    """Posterior draws (M, P) after burn-in and thinning; returns (draws, discard, thin).

    Defaults: discard 2 max τ (at most half the chain), thin max(1, min τ / 2).
    """
    n = chain.shape[0]
    if tau is None or not np.all(np.isfinite(tau)):
        tau = np.full(chain.shape[2], max(1.0, n / 50.0))
    if discard is None:
        discard = int(min(n // 2, math.ceil(2 * float(np.max(tau)))))
    if thin is None:
        thin = max(1, int(0.5 * float(np.min(tau))))
    kept = chain[discard::thin]
    return kept.reshape(-1, chain.shape[2]), int(discard), int(thin)
