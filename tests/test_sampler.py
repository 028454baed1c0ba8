"""The generic sampler layer: known posterior, kill-and-resume, bad files."""
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vpcalib.core.errors import InputError
from vpcalib.sampling.chain import (
    SamplerSettings,
    acceptance_from_chain,
    flat_draws,
    read_chain,
    read_metadata,
    report_from_file,
    run_chain,
)

# A child process running the sampler on a small correlated Gaussian (numpy
# log-probability: quick to start, deterministic), printing each stored step.
CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from vpcalib.sampling.chain import SamplerSettings, run_chain
    prec = np.linalg.inv(np.array([[1.0, 0.6, 0.0], [0.6, 2.0, 0.3], [0.0, 0.3, 0.5]]))
    def lp(t):
        return -0.5 * np.einsum("ki,ij,kj->k", t, prec, t)
    def on_step(n):
        print("step", n, flush=True)
        time.sleep(float(sys.argv[3]))
    p0 = np.random.default_rng(5).normal(size=(12, 3)) * 0.1
    r = run_chain(lp, p0, sys.argv[1], SamplerSettings(max_steps=int(sys.argv[2]), check_every=50,
                  seed=11, progress=False), names=["x", "y", "z"], resume="--resume" in sys.argv,
                  on_step=on_step)
    print("done", r.n_steps, r.stopped_by, flush=True)
    sys.exit(130 if r.stopped_by == "interrupted" else 0)
""")

N_STEPS = 400


def _child(script, path, steps, *extra, delay="0"):
    return subprocess.Popen([sys.executable, str(script), str(path), str(steps), delay, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})


@pytest.fixture(scope="module")
def child_script(tmp_path_factory):
    p = tmp_path_factory.mktemp("child") / "child.py"
    p.write_text(CHILD)
    return p


@pytest.fixture(scope="module")
def reference_chain(child_script, tmp_path_factory):
    """An uninterrupted run of N_STEPS (its own process, like the others)."""
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    proc = _child(child_script, path, N_STEPS)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    chain, lp = read_chain(path)
    return chain, lp


def _kill_part_way(child_script, path, sig, at_step=150):
    proc = _child(child_script, path, N_STEPS, delay="0.005")
    seen = 0
    for line in proc.stdout:
        if line.startswith("step"):
            seen = int(line.split()[1])
            if seen >= at_step:
                proc.send_signal(sig)
                break
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_kill_and_resume_matches_uninterrupted(child_script, reference_chain, tmp_path, sig):
    path = tmp_path / "chain.h5"
    rc, out, err = _kill_part_way(child_script, path, sig)
    if sig == signal.SIGKILL:
        assert rc == -signal.SIGKILL
    else:
        # Ctrl-C is deferred to the end of the step: a clean, resumable stop.
        assert rc == 130, err
        assert "interrupted" in out
    part, _ = read_chain(path)
    assert 150 <= part.shape[0] < N_STEPS   # killed part-way, steps kept
    proc = _child(child_script, path, N_STEPS, "--resume")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    chain, lp = read_chain(path)
    ref, ref_lp = reference_chain
    # Same length, and step for step the same chain: nothing lost, nothing
    # duplicated (the random state is stored with every step).
    assert chain.shape == ref.shape == (N_STEPS, 12, 3)
    np.testing.assert_array_equal(chain, ref)
    np.testing.assert_array_equal(lp, ref_lp)
    np.testing.assert_array_equal(chain[:part.shape[0]], part)


def test_resume_of_finished_chain_adds_nothing(tmp_path):
    lp = lambda t: -0.5 * np.sum(t * t, axis=1)  # noqa: E731
    p0 = np.random.default_rng(0).normal(size=(8, 2))
    s = SamplerSettings(max_steps=60, check_every=20, progress=False, tau_factor=1e6)
    r1 = run_chain(lp, p0, tmp_path / "c.h5", s)
    assert r1.n_steps == 60 and r1.stopped_by == "budget" and not r1.converged
    assert "NOT converged" in r1.message
    r2 = run_chain(lp, p0, tmp_path / "c.h5", s, resume=True)
    assert r2.n_steps == 60 and r2.steps_this_run == 0
    # a larger budget continues the same chain
    r3 = run_chain(lp, p0, tmp_path / "c.h5", SamplerSettings(max_steps=90, check_every=20,
                                                             progress=False, tau_factor=1e6), resume=True)
    assert r3.n_steps == 90 and r3.steps_this_run == 30


def test_linear_gaussian_posterior_mean_and_covariance(tmp_path):
    """y = A θ + noise with a Gaussian prior: the posterior is known exactly."""
    from vpcalib.core._jax import jax, jnp

    rng = np.random.default_rng(42)
    a_mat = rng.normal(size=(8, 3))
    sigma = 0.5
    theta_true = np.array([0.3, -1.0, 2.0])
    y = a_mat @ theta_true + rng.normal(0, sigma, 8)
    mu0, cov0 = np.zeros(3), np.diag([4.0, 4.0, 4.0])
    prec = a_mat.T @ a_mat / sigma ** 2 + np.linalg.inv(cov0)
    cov_post = np.linalg.inv(prec)
    mean_post = cov_post @ (a_mat.T @ y / sigma ** 2 + np.linalg.inv(cov0) @ mu0)

    A, Y, P0 = jnp.asarray(a_mat), jnp.asarray(y), jnp.asarray(np.linalg.inv(cov0))

    def log_post(t):
        r = (Y - A @ t) / sigma
        return -0.5 * r @ r - 0.5 * t @ P0 @ t

    lp = jax.jit(jax.vmap(log_post))
    p0 = mean_post + rng.normal(size=(16, 3)) @ np.linalg.cholesky(cov_post).T
    rep = run_chain(lp, p0, tmp_path / "lg.h5", SamplerSettings(max_steps=6000, seed=1, progress=False),
                    names=["t0", "t1", "t2"])
    assert rep.converged, rep.message
    assert 0.2 < rep.acceptance < 0.9
    chain, _ = read_chain(tmp_path / "lg.h5")
    draws, discard, thin = flat_draws(chain, rep.tau)
    n_eff = (chain.shape[0] - discard) * chain.shape[1] / np.max(rep.tau)
    m = draws.mean(0)
    c = np.cov(draws.T)
    # mean: within 4 Monte-Carlo standard errors (sd / sqrt(n_eff))
    se_m = np.sqrt(np.diag(cov_post) / n_eff)
    assert np.all(np.abs(m - mean_post) < 4 * se_m), (m, mean_post, se_m)
    # covariance entries: var(s_ij) ~ (S_ij^2 + S_ii S_jj) / n_eff
    se_c = np.sqrt((cov_post ** 2 + np.outer(np.diag(cov_post), np.diag(cov_post))) / n_eff)
    assert np.all(np.abs(c - cov_post) < 4 * se_c), (c, cov_post)
    # and not trivially: the prior alone is much wider than the posterior
    assert np.all(np.diag(cov_post) < 0.2 * np.diag(cov0))


def test_acceptance_from_chain_counts_moves():
    chain = np.zeros((5, 2, 1))
    chain[1:, 0, 0] = [1, 1, 2, 3]     # walker 0: moves at steps 1, 3, 4 -> 3 of 4
    np.testing.assert_allclose(acceptance_from_chain(chain), [0.75, 0.0])


def test_truncated_hdf5_is_a_clear_error(tmp_path):
    lp = lambda t: -0.5 * np.sum(t * t, axis=1)  # noqa: E731
    path = tmp_path / "c.h5"
    run_chain(lp, np.random.default_rng(0).normal(size=(8, 2)), path,
              SamplerSettings(max_steps=50, progress=False))
    data = path.read_bytes()
    bad = tmp_path / "bad.h5"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        read_chain(bad)
    with pytest.raises(InputError, match="truncated"):
        report_from_file(bad)
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(InputError, match="HDF5"):
        read_metadata(junk)


def test_hdf5_without_chain_is_a_clear_error(tmp_path):
    import h5py

    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(InputError, match="not a vpcalib posterior chain"):
        read_metadata(path)


def test_resume_with_other_parameters_is_refused(tmp_path):
    lp = lambda t: -0.5 * np.sum(t * t, axis=1)  # noqa: E731
    path = tmp_path / "c.h5"
    s = SamplerSettings(max_steps=30, progress=False)
    run_chain(lp, np.random.default_rng(0).normal(size=(8, 2)), path, s, names=["a", "b"])
    with pytest.raises(InputError, match="other parameters"):
        run_chain(lp, np.random.default_rng(0).normal(size=(8, 2)), path, s, names=["a", "c"], resume=True)
    with pytest.raises(InputError, match="walkers"):
        run_chain(lp, np.random.default_rng(0).normal(size=(10, 2)), path, s, names=["a", "b"], resume=True)


def test_convergence_needs_a_second_tau_estimate():
    # i.i.d. draws: τ ≈ 1, so 200 steps are >= 50 τ; still not converged
    # without an earlier check's τ to show the estimate is stable
    from vpcalib.sampling.chain import autocorr_time, convergence

    chain = np.random.default_rng(0).normal(size=(200, 8, 2))
    ok, tau, msg = convergence(chain, 50.0, None)
    assert not ok and np.max(tau) < 2 and "second check" in msg
    ok, _, msg = convergence(chain, 50.0, autocorr_time(chain[:180]))
    assert ok, msg
    ok, _, msg = convergence(chain, 50.0, 3 * tau)
    assert not ok and "still moving" in msg
