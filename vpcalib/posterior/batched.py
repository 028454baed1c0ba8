"""The calibration's log-posterior as emcee calls it: batches of walkers in
blocks of one compiled size, optionally split over helper processes."""
from __future__ import annotations

import numpy as np

from vpcalib.calibration.objective import log_posterior
from vpcalib.core import aot
from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import chunk_starts, pad_array
from vpcalib.posterior.density import log_posterior_and_grad_batch, log_posterior_batch, sampling_anchor
from vpcalib.sampling.workers import HelperPool


def _committed(tree):
    """``tree`` with every array leaf a device array committed to the first device."""
    return None if tree is None else jax.device_put(tree, jax.devices()[0])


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
        # committed device arrays in every process (a helper gets NumPy): the
        # argument shardings are part of a compiled program's cache key
        self.problem, self.chunk, self.method, self.workers = _committed(problem), chunk, method, workers
        self._anchor = _committed(anchor)
        self._pool = None
        self._compiled = set()               # kinds ("value", "grad") compiled here (and cached)
        self.n_evals = 0
        self.n_newton = 0
        self.n_fallback = 0

    @property
    def anchor(self):
        """The corrector's anchor at θ̂ (:func:`vpcalib.posterior.density.sampling_anchor`),
        built on first use: it solves and compiles, so constructing the
        function stays cheap (a sampler can check its inputs first)."""

        if self.method == "near" and self._anchor is None:
            self._anchor = _committed(sampling_anchor(self.problem))
        return self._anchor

    def _call(self, block):
        x = jnp.asarray(block)
        if self.method == "plain":
            return np.asarray(_log_post_plain(x, self.problem))
        # aot: a warm start (and each helper) reads the traced program instead of tracing it
        r = aot.call(log_posterior_batch, x, self.problem, self.anchor)
        self.n_newton += int(r.n_newton)
        self.n_fallback += int(r.n_fallback)
        return np.asarray(r.value)

    def _call_grad(self, block):
        if self.method == "plain":
            raise ValueError("gradients need method='near' (the fast density)")
        r, g = aot.call(log_posterior_and_grad_batch, jnp.asarray(block), self.problem, self.anchor)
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
        if kind in self._compiled:
            self._pool.submit(kind, parts[1:])
            out = [fn(parts[0])]             # computed here while the helpers compute theirs
        else:
            # first call of this program: compile it here alone (the helpers
            # start meanwhile), so they read it from the persistent compile
            # cache instead of compiling the same program at the same time
            out = [fn(parts[0])]
            self._compiled.add(kind)
            self._pool.submit(kind, parts[1:])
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

