"""The Dask cluster of a study: a LocalCluster on this machine, or a running scheduler.

JAX inside Dask workers, done right:

* one worker **process** per core, one thread each (``processes=True``,
  ``threads_per_worker=1``): XLA's compiled programs are not shared between
  processes, and one thread per process keeps the cores from being
  oversubscribed;
* threads pinned: XLA, OpenMP and BLAS intra-op pools set to one thread
  (:func:`worker_env`), and each local worker's process bound to one core
  (:class:`JaxWorkerSetup`);
* workers started with ``spawn`` (``distributed.worker.multiprocessing-method``),
  never ``fork``: a forked JAX runtime deadlocks;
* the persistent compile cache shared, one per CPU type
  (:func:`jax_cache_for_cpu`: XLA's programs are compiled for the host's
  instruction set, so machines of another CPU model get their own folder).

A remote scheduler's workers are started by whoever runs the cluster
(dask-jobqueue, Kubernetes: docs/study.md); :class:`JaxWorkerSetup` is
registered on them too and sets the same environment before the first task
imports JAX.
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import re
import sys
from pathlib import Path

# the study's one heavy dependency, loaded only by `vpcalib study` (the package's exports are lazy)
from distributed.diagnostics.plugin import WorkerPlugin

from vpcalib.core.errors import InputError

#: Environment that keeps one worker process on one core.
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
}


def available_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def cpu_type() -> str:
    """A short name of this machine's CPU type (architecture + model), for the compile cache."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    model = model or platform.processor() or "cpu"
    slug = re.sub(r"[^A-Za-z0-9]+", "-", model).strip("-").lower()[:40]
    return f"{platform.machine()}-{slug}-{hashlib.sha256(model.encode()).hexdigest()[:6]}"


def default_jax_cache() -> str:
    """The base folder of the compile cache (``$VPCALIB_JAX_CACHE`` or ``~/.cache/vpcalib/jax``)."""
    return os.environ.get("VPCALIB_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "vpcalib", "jax"))


def jax_cache_for_cpu(base: str | None = None) -> str:
    """``base/<cpu type>``: one shared compile cache per CPU type ('' disables the cache)."""
    base = default_jax_cache() if base is None else base
    return os.path.join(base, cpu_type()) if base else ""


def worker_env(jax_cache: str | None = None) -> dict:
    """The environment of a local worker process: single-threaded pools and the compile cache.

    ``jax_cache``: the cache folder (default :func:`default_jax_cache`, the
    one this process uses: same machine, same CPU type, so a study reuses
    what the CLI compiled).
    """
    env = dict(SINGLE_THREAD_ENV)
    env["VPCALIB_JAX_CACHE"] = default_jax_cache() if jax_cache is None else jax_cache
    return env


class JaxWorkerSetup(WorkerPlugin):
    """Dask worker plugin: the single-thread environment and, optionally, a core per worker.

    Registered with ``client.register_plugin``; its ``setup`` runs on every
    worker (also one that restarts) before it takes a task. Environment
    variables already set (by :func:`worker_env` through the nanny) are kept;
    a remote worker gets them here, before the first task imports JAX, and
    with ``jax_cache`` (a folder every worker sees) the compile cache
    ``jax_cache/<cpu type>`` (:func:`jax_cache_for_cpu`).
    ``pin``: bind the worker's process to core ``(worker index) mod cores``
    (LocalCluster names workers 0, 1, ...).
    """

    name = "vpcalib-jax-setup"

    def __init__(self, jax_cache: str | None = None, pin: bool = False):
        self.jax_cache = jax_cache
        self.pin = pin

    def setup(self, worker):
        if "jax" in sys.modules:
            # too late for XLA's flags and the cache folder (read when JAX starts): say so in the worker's log
            logging.getLogger("vpcalib.study").warning(
                "JAX was imported before the vpcalib worker set-up; XLA_FLAGS=%r VPCALIB_JAX_CACHE=%r hold only "
                "if they were set when the worker started", os.environ.get("XLA_FLAGS"),
                os.environ.get("VPCALIB_JAX_CACHE"))
        for k, v in SINGLE_THREAD_ENV.items():
            os.environ.setdefault(k, v)
        if self.jax_cache is not None:
            os.environ["VPCALIB_JAX_CACHE"] = jax_cache_for_cpu(self.jax_cache)
        nthreads = getattr(getattr(worker, "state", None), "nthreads", None) or getattr(worker, "nthreads", 1)
        if nthreads and nthreads > 1:
            logging.getLogger("vpcalib.study").warning(
                "worker %s runs %d threads: start it with --nthreads 1 (one JAX task per process)",
                getattr(worker, "name", "?"), nthreads)
        if self.pin and hasattr(os, "sched_setaffinity"):
            cores = sorted(os.sched_getaffinity(0))
            try:
                k = int(worker.name) % len(cores)
            except (TypeError, ValueError):
                return
            # every thread of the process (affinity is per thread on Linux)
            for tid in os.listdir("/proc/self/task"):
                try:
                    os.sched_setaffinity(int(tid), {cores[k]})
                except OSError:
                    pass

    def teardown(self, worker):
        pass


#: Seconds to wait for a remote scheduler to answer, and for it to have a worker.
CONNECT_TIMEOUT_S = 5.0
WORKERS_TIMEOUT_S = 60.0


def start_client(scheduler: str = "local", workers: int | None = None, *, jax_cache: str | None = None,
                 pin: bool = True, memory_limit="auto", connect_timeout_s: float = CONNECT_TIMEOUT_S,
                 workers_timeout_s: float = WORKERS_TIMEOUT_S):
    """A :class:`distributed.Client` for a study, and the cluster it started (None for a remote one).

    Parameters
    ----------
    scheduler : str       ``"local"`` (a LocalCluster here) or ``tcp://HOST:PORT`` of a running scheduler
    workers : int, optional
        LocalCluster worker processes (default: one per available core).
    jax_cache : str, optional
        Local: the compile cache (default this process's); remote: a folder all
        workers see, one sub-folder per CPU type (default: each worker's own).
    pin : bool            bind each local worker to one core
    connect_timeout_s, workers_timeout_s : float
        Remote: how long the scheduler may take to answer, and to have one worker.

    Raises
    ------
    InputError
        A remote scheduler that does not answer, or has no worker, in time.
    """
    import dask
    from distributed import Client, LocalCluster

    local = scheduler == "local"
    # local workers get the cache through their environment (worker_env)
    plugin = JaxWorkerSetup(None if local else jax_cache, pin=pin and local)
    if local:
        n = workers or available_cores()
        with dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                              # a worker that dies mid-task: its task is retried on another
                              "distributed.scheduler.allowed-failures": 3}):
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   env=worker_env(jax_cache), memory_limit=memory_limit,
                                   dashboard_address=":0", silence_logs=logging.ERROR)
            client = Client(cluster)
    else:
        cluster = None
        try:
            client = Client(scheduler, timeout=f"{connect_timeout_s}s")
        except (OSError, TimeoutError) as e:
            raise InputError(f"no Dask scheduler answered at {scheduler} within {connect_timeout_s:g} s "
                             f"({type(e).__name__})", field="--scheduler",
                             fix="start one (`dask scheduler`, docs/study.md) or check HOST:PORT") from None
        try:
            client.wait_for_workers(1, timeout=workers_timeout_s)
        except (OSError, TimeoutError) as e:
            client.close()
            raise InputError(f"the scheduler at {scheduler} has no worker after {workers_timeout_s:g} s "
                             f"({type(e).__name__})", field="--scheduler",
                             fix="start workers: dask worker " + scheduler + " --nthreads 1") from None
    # every worker, also one that joins later, runs it before its first task
    client.register_plugin(plugin, name=JaxWorkerSetup.name)
    return client, cluster


def dashboard_line(client) -> str:
    """One line: where Dask's dashboard is (or why there is none).

    The scheduler reports a dashboard address even when it was started with
    ``--no-dashboard``, so the address is tried (1 s) before it is printed.
    """
    import socket
    from urllib.parse import urlsplit

    try:
        import bokeh  # noqa: F401
    except ImportError:
        return f"dask dashboard: install bokeh>=3.1 to serve it (would be {client.dashboard_link})"
    link = client.dashboard_link
    url = urlsplit(link)
    try:
        with socket.create_connection((url.hostname, url.port or 80), timeout=1.0):
            pass
    except (OSError, ValueError):
        return f"dask dashboard: none answers at {link} (a scheduler started with --no-dashboard?)"
    return f"dask dashboard: {link}"


__all__ = ["SINGLE_THREAD_ENV", "available_cores", "cpu_type", "default_jax_cache", "jax_cache_for_cpu",
           "worker_env", "JaxWorkerSetup", "start_client", "dashboard_line", "CONNECT_TIMEOUT_S",
           "WORKERS_TIMEOUT_S"]
