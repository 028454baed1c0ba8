"""HMC warm-up: move the metric and the step size to the posterior.

The sampler starts from the calibration optimum θ̂ and its Laplace covariance
Σ (DESIGN §6). Where the photos determine the weights well that is already a
good metric for :class:`vpcalib.sampling.moves.HMCMove`. Where they do not, the
posterior is skewed and wider than Σ: on the benchmark's 34-parameter
calibration log γ[j2] has a flat tail towards weak PIP pulls, twice the
Laplace width, and a sharp wall on the other side (scripts/bench_sample.py).
Then the Laplace metric mixes slowly.

The warm-up runs a few short windows of HMC, each started where the last one
ended. After each window but the last:

* the whitening centre moves to the mean of the window's second half and
  the metric becomes that half's covariance, shrunk towards the Laplace
  covariance rescaled to the sample's standard deviations
  (:func:`metric_from_draws`), since 16 walkers × tens of steps estimate
  a 34 × 34 covariance only roughly;
* the step size is tuned during every window towards a target mean acceptance
  probability (a Robbins-Monro update of log ε; the window's result is the
  average of the second half's iterates), and the number of leapfrog steps
  keeps the trajectory length. The last window only tunes the step size, for
  the metric the chain will use.

The fast log-posterior's anchor stays at θ̂: started from an anchor
elsewhere, its corrector can certify another local minimum of a chord's
energy than the reference density finds (seen 1.5 Laplace sd out on a
4-chord calibration), which would change the density sampled.

Warm-up draws are not posterior draws (the move changes as it goes) and are
not stored in the chain. What the chain needs from the warm-up
(:class:`Adaptation`) is stored in its file's metadata, window by window, so
that ``--resume`` rebuilds exactly the same move, and a run killed during
the warm-up restarts only the window it was in. Every window draws from its
own seed, so a resumed warm-up equals an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from vpcalib.sampling.moves import HMCMove
from vpcalib.sampling.reparam import reparam_from_json

#: A warm-up window accepting under this share of its steps warns (the sampler is stuck).
STALLED_ACCEPTANCE = 0.05
#: Default warm-up window lengths (steps): a short window finds the
#: posterior's bulk, a longer one estimates its covariance, and the last one
#: tunes the step size for that metric (metric and anchor kept).
DEFAULT_WINDOWS = (20, 40, 20)


@dataclass(frozen=True)
class WarmupSettings:
    """How to warm up.

    Attributes
    ----------
    windows : tuple of int
        Steps of each window (at least 2 windows, or () for no warm-up):
        the metric and anchor are re-estimated after each but the last.
    target_accept : float
        Mean HMC acceptance probability the step size is tuned to.
    shrink : float
        Weight of the rescaled Laplace covariance in the metric (0: the
        sample covariance alone).
    trajectory : float
        Leapfrog trajectory length ε × n_steps in whitened units, kept as ε
        is tuned (≈ π/2 carries a walker across a Gaussian's bulk).
    max_scale : float
        Sample sd / Laplace sd is clipped to [1 / max_scale, max_scale] in
        the rescaled Laplace covariance.
    """

    windows: tuple = DEFAULT_WINDOWS
    target_accept: float = 0.65
    shrink: float = 0.2
    trajectory: float = 1.6
    max_scale: float = 4.0

    def __post_init__(self):
        if any(int(w) < 4 for w in self.windows) or len(self.windows) == 1:
            raise ValueError(f"warm-up windows must be () or >= 2 windows of >= 4 steps, got {self.windows}")
        if not 0.0 < self.target_accept < 1.0 or not 0.0 <= self.shrink <= 1.0:
            raise ValueError(f"target_accept must be in (0, 1) and shrink in [0, 1], "
                             f"got {self.target_accept}, {self.shrink}")
        if not self.trajectory > 0 or not self.max_scale >= 1:
            raise ValueError(f"trajectory must be > 0 and max_scale >= 1, got {self.trajectory}, {self.max_scale}")

    @property
    def n_steps(self) -> int:
        return int(sum(self.windows))

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "windows": list(self.windows)}

    @classmethod
    def from_json(cls, doc: dict) -> "WarmupSettings":
        return cls(**{**doc, "windows": tuple(doc["windows"])})


@dataclass(frozen=True)
class Adaptation:
    """The HMC move after a warm-up (or its start, before any window).

    Attributes
    ----------
    centre : (P,) float64   the whitening centre
    chol : (P, P) float64   lower Cholesky factor of the metric (θ units)
    step_size : float       leapfrog step ε in whitened units
    n_leapfrog : int        leapfrog steps per HMC step
    coords : (W, P) float64 walker positions at the end of the last window
    windows : tuple of dict one record per window done: steps, acceptance,
                            step size, wall seconds
    reparam : dict or None  the coordinates ``centre`` and ``chol`` are in, when a
                            window refitted them (``to_json`` of the map,
                            :func:`vpcalib.sampling.reparam.reparam_from_json`);
                            None: the run's own coordinates
    """

    centre: np.ndarray
    chol: np.ndarray
    step_size: float
    n_leapfrog: int
    coords: np.ndarray
    windows: tuple = ()
    reparam: dict | None = None

    @property
    def n_steps(self) -> int:
        return int(sum(w["steps"] for w in self.windows))

    @property
    def wall_s(self) -> float:
        return float(sum(w["wall_s"] for w in self.windows))

    def to_json(self) -> dict:
        return {"centre": self.centre.tolist(), "chol": self.chol.tolist(), "step_size": self.step_size,
                "n_leapfrog": self.n_leapfrog, "coords": self.coords.tolist(), "windows": list(self.windows),
                "reparam": self.reparam}

    @classmethod
    def from_json(cls, doc: dict) -> "Adaptation":
        return cls(centre=np.asarray(doc["centre"], float), chol=np.asarray(doc["chol"], float),
                   step_size=float(doc["step_size"]), n_leapfrog=int(doc["n_leapfrog"]),
                   coords=np.asarray(doc["coords"], float), windows=tuple(doc["windows"]),
                   reparam=doc.get("reparam"))


#: The shortest warm-up :func:`windows_for` splits: windows n//4, n - 2(n//4), n//4, each >= 4.
MIN_WARMUP_STEPS = 16


def windows_for(n_steps: int) -> tuple:
    """Window lengths for a warm-up of ``n_steps`` steps in all: a quarter,
    a half, a quarter (as :data:`DEFAULT_WINDOWS`); () for 0."""
    n = int(n_steps)
    if n == 0:
        return ()
    if n < MIN_WARMUP_STEPS:
        # the first and last windows get n // 4 steps each, and need >= 4
        raise ValueError(f"a warm-up needs >= {MIN_WARMUP_STEPS} steps (3 windows of >= 4), got {n}")
    a = n // 4
    return (a, n - 2 * a, a)


def n_leapfrog_for(step_size: float, trajectory: float) -> int:
    """Leapfrog steps that make a trajectory of length ``trajectory``."""
    return max(1, int(math.ceil(trajectory / step_size - 1e-9)))


def metric_from_draws(draws: np.ndarray, laplace_chol: np.ndarray, lower, upper, shrink: float = 0.2,
                      max_scale: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Centre (P,) and metric Cholesky factor (P, P) from warm-up draws (M, P).

    The metric is (1 − shrink) C + shrink D Σ D: C the draws' covariance, Σ
    the Laplace covariance ``laplace_chol @ laplace_chol.T`` and D its
    rescaling to the draws' standard deviations, clipped to [1/max_scale,
    max_scale]; so few draws cannot make the metric singular. The centre is
    the draws' mean, kept 1e-3 of the support inside ``lower``/``upper``.
    """
    x = np.asarray(draws, float)
    L = np.asarray(laplace_chol, float)
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if x.ndim != 2 or x.shape[1] != L.shape[0] or x.shape[0] < 2:
        raise ValueError(f"draws must be (M >= 2, {L.shape[0]}), got {x.shape}")
    width = upper - lower
    margin = np.where(np.isfinite(width), 1e-3 * width, 0.0)     # ±inf: an unbounded coordinate
    centre = np.clip(x.mean(axis=0), lower + margin, upper - margin)
    cov = np.cov(x.T).reshape(L.shape)
    lap_sd = np.sqrt(np.sum(L * L, axis=1))
    d = np.clip(np.sqrt(np.clip(np.diag(cov), 0, None)) / lap_sd, 1.0 / max_scale, max_scale)
    Ld = d[:, None] * L
    metric = (1.0 - shrink) * cov + shrink * (Ld @ Ld.T)
    try:
        return centre, np.linalg.cholesky(0.5 * (metric + metric.T))
    except np.linalg.LinAlgError:       # shrink 0 with too few draws: fall back to the rescaled Laplace
        return centre, Ld


def warm_up(log_posterior: Callable, start: Adaptation, laplace_chol: np.ndarray,
            settings: WarmupSettings, lower, upper, *, seed: int = 0,
            on_window: Callable[[Adaptation], None] | None = None,
            on_step: Callable[[int], None] | None = None, stop: Callable[[], bool] | None = None,
            progress: bool = True, stream=None, reparam=None, refit: Callable | None = None,
            laplace_in: Callable | None = None) -> tuple[Adaptation, bool]:
    """Run the warm-up windows not yet in ``start.windows``.

    Parameters
    ----------
    log_posterior : callable
        ``f(theta (W, P)) -> (W,)`` with ``f.value_and_grad(theta) -> ((W,),
        (W, P))``, as :class:`vpcalib.posterior.run.BatchedLogPosterior`.
    start : Adaptation
        Where the warm-up stands: the Laplace start (no windows) or a
        resumed one.
    laplace_chol : (P, P)
        Lower Cholesky factor of the Laplace covariance (the shrinkage
        target of :func:`metric_from_draws`).
    settings : WarmupSettings
    lower, upper : (P,) prior support (for the centre)
    seed : int
        Window k draws from seed + 1000 (k + 1).
    on_window : callable, optional
        Called with the adaptation after every window (the checkpoint).
    on_step : callable, optional
        Called with the warm-up step count after every step.
    stop : callable, optional
        Polled after every step; True ends the warm-up early (interrupted),
        at the last completed window.
    reparam : :class:`vpcalib.sampling.reparam.Funnel`, optional
        Coordinates the HMC move runs in (:class:`HMCMove`); the centre,
        metric, ``laplace_chol`` and ``lower``/``upper`` are then in those
        coordinates (±inf where unbounded), the walkers' ``coords`` in θ.
    refit : callable, optional
        ``refit(draws θ (M, P)) -> map``: after each window but the last, new
        coordinates fitted to the second half's draws (e.g. a
        :class:`~vpcalib.sampling.reparam.SinhArcsinh` of the log-weights
        composed with ``reparam``); the metric is then estimated in them, the
        next windows and the chain run in them (``Adaptation.reparam``).
        Needs ``laplace_in(map) -> (P, P)``: the Laplace factor in a map's
        coordinates (the metric's shrinkage target there).

    Returns
    -------
    (Adaptation, completed) : the adaptation after the last completed window,
        and whether all windows are done.
    """
    import sys

    import emcee

    stream = sys.stderr if stream is None else stream
    if (refit is not None or start.reparam is not None) and laplace_in is None:
        raise ValueError("refit, and a resume after a refitting window, need laplace_in")
    ad = start
    base = ad.n_steps
    if ad.reparam is not None:          # resumed after a refitting window
        reparam = reparam_from_json(ad.reparam)
        laplace_chol = laplace_in(reparam)
    for k in range(len(ad.windows), len(settings.windows)):
        n = int(settings.windows[k])
        t0 = time.perf_counter()
        move = HMCMove(log_posterior.value_and_grad, ad.centre, ad.chol, ad.step_size, ad.n_leapfrog,
                       reparam=reparam)
        W, P = ad.coords.shape
        sampler = emcee.EnsembleSampler(W, P, log_posterior, vectorize=True, moves=[(move, 1.0)])
        state = emcee.State(ad.coords, random_state=np.random.RandomState(seed + 1000 * (k + 1)).get_state())
        log_eps, probs, keep, logs = math.log(ad.step_size), [], [], []
        for i, st in enumerate(sampler.sample(state, iterations=n, store=False, skip_initial_state_check=True)):
            a = float(np.mean(move.last_accept_prob))
            probs.append(a)
            # Robbins-Monro on log ε towards the target acceptance probability
            log_eps += (a - settings.target_accept) / math.sqrt(i + 1.0)
            log_eps = min(max(log_eps, math.log(1e-3)), math.log(2.0))
            move.step_size = math.exp(log_eps)
            move.n_steps = n_leapfrog_for(move.step_size, settings.trajectory)
            if i >= n // 2:
                keep.append(np.array(st.coords))        # θ
                logs.append(log_eps)
            if on_step is not None:
                on_step(base + i + 1)
            if stop is not None and stop():
                return ad, False
        rp_doc = ad.reparam
        if k < len(settings.windows) - 1:
            draws = np.concatenate(keep)
            if refit is not None:
                reparam = refit(draws)
                laplace_chol = laplace_in(reparam)
                rp_doc = reparam.to_json()
            if reparam is not None:
                draws = reparam.from_theta(draws)
            centre, chol = metric_from_draws(draws, laplace_chol, lower, upper,
                                             settings.shrink, settings.max_scale)
        else:
            centre, chol = ad.centre, ad.chol
        # the iterates' average, not the last one: a single step's acceptance
        # is a noisy estimate and the last iterate carries that noise
        eps = math.exp(float(np.mean(logs)))
        rec = {"steps": n, "acceptance": float(np.mean(probs[n // 2:])), "step_size": eps,
               "wall_s": time.perf_counter() - t0}
        ad = Adaptation(centre=centre, chol=chol, step_size=eps,
                        n_leapfrog=n_leapfrog_for(eps, settings.trajectory), coords=np.array(st.coords),
                        windows=ad.windows + (rec,), reparam=rp_doc)
        base += n
        if progress:
            stream.write(f"warm-up window {k + 1}/{len(settings.windows)}: {n} steps in {rec['wall_s']:.1f} s, "
                         f"acceptance {rec['acceptance']:.2f}, step {eps:.3f} x {ad.n_leapfrog}\n")
            if rec["acceptance"] < STALLED_ACCEPTANCE:
                # a newcomer's misfit calibration: 0.00, 215 s a window, then minutes more with no line
                stream.write(f"WARNING: HMC accepts almost no step here (acceptance {rec['acceptance']:.2f}: a "
                             f"posterior this badly scaled, e.g. of a calibration that does not fit its "
                             f"measurements, takes tiny steps, {ad.n_leapfrog} gradients each); stop it (Ctrl-C) "
                             f"and try `--move mixed`, or fix the calibration first\n")
            stream.flush()
        if on_window is not None:
            on_window(ad)
    return ad, True

