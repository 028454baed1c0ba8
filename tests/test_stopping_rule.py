"""The sampler's stopping rule on synthetic τ sequences (fast, no JAX)."""
import numpy as np
import pytest

from vpcalib.sampling.chain import autocorr_time, convergence, tau_moved


def test_noise_on_a_small_tau_does_not_block():
    # the funnel demo chain's case: max τ 2.7, a parameter of τ ≈ 1.5 moving by 0.2 steps
    # (13 % of its own τ, 7 % of the largest): stable
    prev = np.array([2.68, 1.50, 2.00])
    now = np.array([2.70, 1.70, 2.02])
    assert np.max(np.abs(now - prev) / now) > 0.1     # the old per-parameter rule: moving
    assert tau_moved(now, prev) < 0.1


def test_the_largest_tau_must_still_be_stable():
    # the τ that sets the chain length growing by 15 %: not stable
    assert tau_moved([23.0, 1.5], [20.0, 1.5]) == pytest.approx(3 / 23)
    # a small τ that jumps towards the largest (a direction just found): not stable
    assert tau_moved([10.0, 8.0], [10.0, 2.0]) == pytest.approx(0.6)
    # a new largest τ: not stable
    assert tau_moved([12.0, 3.0], [3.0, 3.0]) > 0.1


def test_stable_sequence_and_bad_shapes():
    assert tau_moved([5.0, 1.2], [5.0, 1.2]) == 0.0
    with pytest.raises(ValueError):
        tau_moved([1.0, 2.0], [1.0])


def test_convergence_uses_the_largest_tau():
    chain = np.random.default_rng(0).normal(size=(200, 8, 2))
    tau = autocorr_time(chain)
    k = int(np.argmin(tau))
    # the smaller τ off by 8 % of the largest but far more of its own: converged
    prev = tau.copy()
    prev[k] = tau[k] - 0.08 * np.max(tau)
    ok, _, msg = convergence(chain, 50.0, prev)
    assert ok, msg
    prev[k] = tau[k] - 0.2 * np.max(tau)
    ok, _, msg = convergence(chain, 50.0, prev)
    assert not ok and "of the largest τ" in msg
