"""Helper processes share a batch's evaluation (vpcalib.sampling.workers): same density
and gradient as one process, counters added up, helpers that survive a Ctrl-C,
report their errors and exit with their parent's pipe."""
import os
import signal

import numpy as np
import pytest

from vpcalib.posterior.batched import BatchedLogPosterior, batched_log_posterior
from vpcalib.posterior.run import initial_walkers
from vpcalib.sampling.workers import HelperPool, available_cores, resolve_workers

W = 6  # the shapes the posterior and coverage tests compile: (6, P) and, in two parts, (3, P)


@pytest.fixture(scope="module")
def cal(calibrated_player):
    res = calibrated_player(3, ["C", "G"], ()).fit
    one = batched_log_posterior(res.problem, chunk=W)
    # walkers near θ̂ and far out (the far ones take the Newton / full stages)
    th = np.concatenate([
        initial_walkers(res.theta, res.cov, res.problem.lower, res.problem.upper, 4, seed=1),
        initial_walkers(res.theta, res.cov, res.problem.lower, res.problem.upper, 2, seed=2, scale=4.0)])
    return res, one, th


def test_resolve_workers_divides_the_batch():
    assert resolve_workers(1, 16) == 1
    assert resolve_workers(3, 16) == 2          # 3 does not divide 16
    assert resolve_workers(8, 6) == 3           # parts of at least 2 walkers
    k = resolve_workers("auto", 16)
    assert 1 <= k <= min(available_cores(), 4) and 16 % k == 0
    for bad in (0, -1, 1.5, "two", True):
        with pytest.raises(ValueError, match="workers"):
            resolve_workers(bad, 16)
    with pytest.raises(ValueError, match="chunk"):
        batched_log_posterior(None, chunk=7, workers=2)


@pytest.mark.slow
def test_two_processes_give_the_same_density_gradient_and_counts(cal):
    res, one, th = cal
    v1, g1 = one.value_and_grad(th)
    n1 = (one.n_newton, one.n_fallback)
    with batched_log_posterior(res.problem, chunk=W, anchor=one.anchor, workers=2) as two:
        v2, g2 = two.value_and_grad(th)
        assert (two.n_newton, two.n_fallback) == n1
        assert n1[0] > 0                        # the far walkers did reach the later stages
        lp2 = two(th[:5])                       # a short batch is padded, as with one process
        procs = list(two._pool._procs)
        assert all(p.is_alive() for p in procs)
    assert not any(p.is_alive() for p in procs)  # the context manager stopped them
    assert np.all(np.isfinite(v1))
    # different batch shapes: equal to rounding, not bit for bit
    np.testing.assert_allclose(v2, v1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(g2, g1, rtol=1e-7, atol=1e-7 * np.max(np.abs(g1)))
    np.testing.assert_allclose(lp2, v1[:5], rtol=0, atol=1e-9)


@pytest.mark.slow
def test_helper_ignores_ctrl_c_reports_errors_and_exits_with_its_pipe(cal):
    res, one, th = cal
    pool = HelperPool(1, BatchedLogPosterior, (res.problem, None, "near", one.anchor))
    try:
        os.kill(pool._procs[0].pid, signal.SIGINT)  # a Ctrl-C reaches the whole process group
        pool.submit("value", [th[3:]])              # the part shape of the test above: compiled
        ((v, _),) = pool.collect()
        np.testing.assert_allclose(v, one(th)[3:], rtol=0, atol=1e-9)
        pool.submit("grad", [th[3:, :-1]])          # a wrong-shaped part
        with pytest.raises(RuntimeError, match="helper process failed"):
            pool.collect()
        assert pool._procs == []                    # a failure stops the helpers
    finally:
        pool.close()
    pool = HelperPool(1, BatchedLogPosterior, (res.problem, None, "near", one.anchor))
    proc = pool._procs[0]
    pool._conns[0].close()                      # the parent's end closes, as when it is killed
    proc.join(timeout=60)
    assert proc.exitcode == 0


class _Pool:
    """A stand-in for HelperPool that records when parts are submitted."""

    def __init__(self, log):
        self.log = log

    def submit(self, kind, parts):
        self.log.append(("submit", kind))
        self._parts = parts

    def collect(self):
        return [(np.asarray(p)[:, 0] * 10.0, (0, 0)) for p in self._parts]

    def close(self):
        pass


def test_first_call_of_a_program_compiles_here_before_the_helpers_run():
    # the helpers then read the compiled program from the persistent cache
    # instead of compiling the same program at the same time (the demo's
    # sampler compiled its two big programs once per process, concurrently)
    log = []
    f = BatchedLogPosterior(None, chunk=4, workers=2)
    f._pool = _Pool(log)

    def here(kind):
        def fn(block):
            log.append(("here", kind))
            return np.asarray(block)[:, 0] * 10.0
        return fn

    th = np.arange(8.0).reshape(4, 2)
    got = f._blocks(here("value"), "value", th)
    np.testing.assert_array_equal(got, th[:, 0] * 10.0)
    f._blocks(here("value"), "value", th)
    f._blocks(here("grad"), "grad", th)
    assert log == [("here", "value"), ("submit", "value"),      # first: compiled here first
                   ("submit", "value"), ("here", "value"),      # then in parallel, as before
                   ("here", "grad"), ("submit", "grad")]        # another program: first again
