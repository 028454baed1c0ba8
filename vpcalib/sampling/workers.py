"""Helper processes that evaluate parts of a walker batch on the other cores.

On CPU one evaluation of the batched log-posterior runs on one core: its
operations (26×26 factorisations, a few hundred chords) are too small for
XLA's intra-op threads, and two JAX computations started from threads of one
process share its thread pool (in tests they wedged it). So the batch is
split instead: part 0 is computed here while parts 1..k-1 are computed by k-1
helper processes, each holding the same problem and anchor and running the
same compiled program. On the shared 2-core machine, two processes took
the demo calibration to convergence 1.4-1.6× faster than one
(``vpcalib sample ... --workers 2`` against ``--workers 1``, docs/uncertainty.md).

A helper is started with ``spawn`` (JAX is not fork-safe), ignores SIGINT
(a Ctrl-C is the sampler's to handle, at the end of its step) and exits when
its pipe closes, so a killed sampler leaves no process behind.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import threading
import traceback

import numpy as np

#: Largest default number of processes (beyond a few, the batch parts get too
#: small for vmap to pay).
MAX_AUTO_WORKERS = 4


def available_cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def resolve_workers(workers, n_walkers: int) -> int:
    """Processes for a batch of ``n_walkers``: ``workers`` if an int, or for
    ``"auto"`` one per available core (at most MAX_AUTO_WORKERS); reduced so
    that it divides the batch into equal parts of at least 2 walkers."""
    if workers == "auto":
        k = min(available_cores(), MAX_AUTO_WORKERS)
    elif isinstance(workers, (int, np.integer)) and not isinstance(workers, bool) and workers >= 1:
        k = int(workers)
    else:
        raise ValueError(f"workers must be 'auto' or an int >= 1, not {workers!r}")
    k = max(1, min(k, n_walkers // 2))
    while n_walkers % k:
        k -= 1
    return k


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored while helpers start: a child started with it ignored
    keeps it ignored from its first instruction (Python installs its
    KeyboardInterrupt handler only over the default), so a Ctrl-C during
    its start-up cannot kill it. Only the main thread may change handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _counts(f) -> tuple:
    return tuple(f.counts()) if hasattr(f, "counts") else ()


def _serve(conn, factory, args) -> None:
    """A helper's loop: ``(kind, theta)`` in, ``("ok", result, counts)`` or
    ``("error", text)`` out, until the pipe closes or ``("stop",)``.

    ``factory(*args)`` builds the function served (the helper's own copy of the
    caller's density); "value" calls it, "grad" calls its ``value_and_grad``;
    ``counts`` is how much its optional ``counts()`` tuple grew in the call."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    f = factory(*args)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "stop":
            return
        try:
            kind, theta = msg
            before = _counts(f)
            out = f(theta) if kind == "value" else f.value_and_grad(theta)
            conn.send(("ok", out, tuple(a - b for a, b in zip(_counts(f), before))))
        except Exception:                       # noqa: BLE001 - reported to the parent
            conn.send(("error", traceback.format_exc()))


class HelperPool:
    """``n`` helper processes, each serving its own ``factory(*args)``.

    Parameters
    ----------
    n : int
        Helper processes (the caller computes one more part itself).
    factory : callable
        Picklable (a module-level function or class) that builds, in the
        helper, the batched function to serve: ``f(theta (k, P)) -> (k,)``
        and, for "grad" requests, ``f.value_and_grad(theta)``; optionally
        ``f.counts() -> tuple of int`` (statistics summed back to the caller).
    args : tuple
        Its arguments; pytrees of JAX arrays travel as NumPy arrays.
    """

    def __init__(self, n: int, factory, args: tuple = ()):
        import jax

        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        args_np = jax.tree_util.tree_map(
            lambda a: np.asarray(a) if isinstance(a, jax.Array) else a, tuple(args))
        with _sigint_ignored():
            for _ in range(n):
                here, there = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(there, factory, args_np), daemon=True)
                proc.start()
                there.close()
                self._conns.append(here)
                self._procs.append(proc)

    def __len__(self) -> int:
        return len(self._conns)

    def submit(self, kind: str, parts) -> None:
        """Send one part (k_i, P) to each helper; ``kind`` "value" or "grad"."""
        for c, proc, part in zip(self._conns, self._procs, parts):
            try:
                c.send((kind, np.asarray(part)))
            except OSError:
                self.close()
                raise RuntimeError(f"a helper process exited (pid {proc.pid}, "
                                   f"code {proc.exitcode})") from None

    def collect(self) -> list:
        """The helpers' results in order: (result, counts) each."""
        out, err = [], None
        for c, proc in zip(self._conns, self._procs):
            try:
                msg = c.recv()
            except (EOFError, OSError):
                msg = ("error", f"helper process {proc.pid} exited (code {proc.exitcode})")
            if msg[0] == "error":
                err = err or msg[1]
            else:
                out.append(msg[1:])
        if err is not None:
            self.close()
            raise RuntimeError(f"a helper process failed:\n{err}")
        return out

    def close(self) -> None:
        """Stop the helpers (idempotent)."""
        for c in self._conns:
            try:
                c.send(("stop",))
                c.close()
            except (OSError, ValueError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []
