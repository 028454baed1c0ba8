"""The posterior of a calibration through the CLI: sample, summarize, table; bad input."""
import json

import numpy as np
import pytest

from vpcalib.calibration.document import calibration_fingerprint
from vpcalib.cli.main import main
from vpcalib.core.io import read_json, validate
from vpcalib.posterior.run import initial_walkers

FIT = ["C", "G"]
HOLD = ["Am", "Em"]


# The sampler end to end through the CLI on a calibrated player (minutes): the slow tier.
pytestmark = pytest.mark.slow

def _write_calibration(path, syn):
    import vpcalib.calibration as cal
    from vpcalib.core.io import write_json

    doc = cal.result_document(syn.fit, syn.measurements, holdout_photos=syn.holdout)
    write_json(path, doc, "calibration")
    return syn


@pytest.fixture(scope="module")
def work(tmp_path_factory, calibrated_player):
    d = tmp_path_factory.mktemp("post")
    syn_a = _write_calibration(d / "cal_a.json", calibrated_player(3, FIT, HOLD))
    _write_calibration(d / "cal_b.json", calibrated_player(4, FIT, HOLD))
    rc = main(["sample", str(d / "cal_a.json"), "--out", str(d / "post.h5"), "--steps", "60",
               "--walkers", "6", "--check-every", "20", "--warmup", "0", "--workers", "2", "--quiet"])
    assert rc == 3          # written, NOT converged (60 steps cannot be 50 τ): docs/cli.md's 'done but flagged'
    return d, syn_a


def test_sample_summarize_writes_valid_summary(work, capsys):
    d, syn = work
    rc = main(["summarize", str(d / "post.h5"), "--out", str(d / "post.json")])
    cap = capsys.readouterr()
    out = cap.out
    assert rc == 3          # written, flagged: one line says so and how to run the chain longer
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and "NOT converged" in err[0] and "--resume --steps " in err[0], err
    doc = read_json(d / "post.json", "posterior_summary")
    assert doc["format"] == "vpcalib.posterior_summary"
    assert doc["chain"]["n_steps"] == 60 and doc["chain"]["n_walkers"] == 6
    assert doc["names"] == list(syn.fit.problem.theta_names)
    # 60 steps of the Laplace-metric HMC (no warm-up) cannot be 50 τ: the
    # summary must say so plainly
    assert doc["convergence"]["converged"] is False
    assert "NOT converged" in doc["convergence"]["message"] and "NOT converged" in out
    for e, hat, se in zip(doc["parameters"], syn.fit.theta, syn.fit.std_errors):
        assert e["q025"] <= e["q16"] <= e["median"] <= e["q84"] <= e["q975"]
        # the posterior sits where the calibration put it, with a similar width
        assert abs(e["median"] - hat) < 1.5 * se
        assert 0.4 < e["std"] / se < 2.5
    assert len(doc["draws"]) == min(200, doc["chain"]["n_draws"])


@pytest.mark.parametrize("src", ["post.json", "post.h5"])
def test_posterior_predictive_table(work, src):
    d, syn = work
    if src == "post.json" and not (d / "post.json").exists():
        assert main(["summarize", str(d / "post.h5"), "--out", str(d / "post.json")]) == 3
    out = d / f"table_{src}.json"
    rc = main(["table", "--params", str(d / src), "--select", "C,Am,Em", "--out", str(out), "--quiet"])
    assert rc == 0
    table = json.loads(out.read_text())
    validate(table, "pose_table")
    assert table["posterior"]["n_draws"] >= 50
    hand = syn.fit.problem.hand
    for e in table["positions"]:
        lo, hi, mean = (np.asarray(e[k]) for k in ("a_q05", "a_q95", "a_mean"))
        assert np.all(lo <= mean + 1e-12) and np.all(mean <= hi + 1e-12)
        # the angles in radians are the normalised ones mapped through the range of motion
        rom = np.asarray(hand.rom_rad)
        np.testing.assert_allclose(e["angles_rad_q05"], rom[..., 0] + lo * (rom[..., 1] - rom[..., 0]),
                                   atol=1e-8)
        # the weights move at least some joints: non-zero spread somewhere
        assert np.max(e["angles_rad_std"]) > np.radians(0.01)
        assert e["draws_converged"] > 0.5


def test_resume_with_another_calibration_is_refused(work, capsys):
    d, _ = work
    rc = main(["sample", str(d / "cal_b.json"), "--out", str(d / "post.h5"), "--steps", "80",
               "--walkers", "6", "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "another calibration" in err and "post.h5" in err and "Traceback" not in err


def test_table_with_replaced_calibration_is_refused(work, tmp_path, capsys):
    d, _ = work
    # a summary pointing to a calibration whose content changed since sampling
    doc = json.loads((d / "post.json").read_text()) if (d / "post.json").exists() else None
    if doc is None:
        assert main(["summarize", str(d / "post.h5"), "--out", str(d / "post.json")]) == 3
        doc = json.loads((d / "post.json").read_text())
    doc["calibration"]["path"] = str(d / "cal_b.json")
    (tmp_path / "other.json").write_text(json.dumps(doc))
    capsys.readouterr()
    rc = main(["table", "--params", str(tmp_path / "other.json"), "--select", "C", "--out",
               str(tmp_path / "t.json"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "not the calibration this posterior was sampled from" in err
    assert not (tmp_path / "t.json").exists()


def test_truncated_chain_is_a_clear_error(work, tmp_path, capsys):
    d, _ = work
    data = (d / "post.h5").read_bytes()
    bad = tmp_path / "cut.h5"
    bad.write_bytes(data[: len(data) // 3])
    for argv in (["summarize", str(bad), "--out", str(tmp_path / "s.json")],
                 ["table", "--params", str(bad), "--out", str(tmp_path / "t.json"), "--quiet"],
                 ["sample", str(d / "cal_a.json"), "--out", str(bad), "--resume", "--walkers", "6", "--quiet"]):
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 2, argv
        assert "truncated" in err and "cut.h5" in err and "Traceback" not in err


def test_fingerprint_ignores_timing_but_not_theta(work):
    d, _ = work
    doc = json.loads((d / "cal_a.json").read_text())
    fp = calibration_fingerprint(doc)
    doc["convergence"]["wall_s"] = 123.0
    assert calibration_fingerprint(doc) == fp
    doc["theta"]["values"][0] += 1e-6
    assert calibration_fingerprint(doc) != fp


def test_initial_walkers_follow_laplace_and_stay_inside():
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    lo, hi = np.array([-0.3, -1.0]), np.array([1.0, 1.0])
    w = initial_walkers([0.0, 0.0], cov, lo, hi, 4000, seed=1)
    assert np.all((w > lo) & (w < hi))
    # bound at -0.3 truncates dimension 0 (1.5 sd): only dimension 1 keeps its spread
    assert abs(np.std(w[:, 1]) - 0.3) < 0.03
    assert np.min(w[:, 0]) > -0.3
    # degenerate covariance falls back to the given standard errors
    w2 = initial_walkers([0.5, 0.0], np.full((2, 2), np.nan), lo, hi, 2000, seed=2, std_errors=[0.01, 0.02])
    np.testing.assert_allclose(np.std(w2, axis=0), [0.01, 0.02], rtol=0.1)


def test_plots_are_written_with_captions(work, tmp_path):
    from vpcalib.cli.summarize import posterior_figures
    from vpcalib.posterior.plots import predictive_bands

    d, _ = work
    if not (d / "post.json").exists():
        assert main(["summarize", str(d / "post.h5"), "--out", str(d / "post.json")]) == 3
    doc = json.loads((d / "post.json").read_text())
    figs = posterior_figures(d / "post.h5", doc, tmp_path)
    tables = sorted(d.glob("table_*.json"))
    if tables:
        figs.append(predictive_bands(json.loads(tables[0].read_text()), tmp_path / "bands.png"))
    assert len(figs) >= 3
    for f in figs:
        data = open(f.path, "rb").read(8)
        assert data.startswith(b"\x89PNG") and len(f.caption) > 20


def test_existing_chain_is_not_overwritten_without_resume(work, capsys):
    d, _ = work
    before = (d / "post.h5").read_bytes()
    rc = main(["sample", str(d / "cal_a.json"), "--out", str(d / "post.h5"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--resume" in err
    assert (d / "post.h5").read_bytes() == before


def test_resumed_cli_chain_equals_uninterrupted(work):
    # the Laplace + stretch moves draw from emcee's stored random state, so a
    # stop-and-resume is step for step the uninterrupted chain
    from vpcalib.sampling.chain import read_chain

    d, _ = work
    args = ["sample", str(d / "cal_a.json"), "--out", str(d / "part.h5"), "--walkers", "6",
            "--check-every", "20", "--warmup", "0", "--workers", "2", "--quiet"]
    assert main(args + ["--steps", "30"]) == 3          # not converged: written, flagged
    assert main(args + ["--steps", "60", "--resume"]) == 3
    part, lp_part = read_chain(d / "part.h5")
    full, lp_full = read_chain(d / "post.h5")
    assert part.shape == full.shape == (60, 6, len(full[0, 0]))
    np.testing.assert_array_equal(part, full)
    np.testing.assert_array_equal(lp_part, lp_full)


def test_a_project_moved_whole_finds_its_calibration_beside_the_posterior(work, tmp_path, capsys):
    """posterior.json records the calibration's absolute path: a copied or moved project finds
    the calibration of that name beside the posterior (same fingerprint); a different file of
    that name there is refused as before, and none at all says where it looked."""
    import shutil

    d, _ = work
    if not (d / "post.json").exists():
        assert main(["summarize", str(d / "post.h5"), "--out", str(d / "post.json")]) == 3
    moved = tmp_path / "moved"
    moved.mkdir()
    doc = json.loads((d / "post.json").read_text())
    doc["calibration"]["path"] = str(tmp_path / "gone" / "cal_a.json")      # where it was: gone
    (moved / "post.json").write_text(json.dumps(doc))
    shutil.copy(d / "cal_a.json", moved / "cal_a.json")
    capsys.readouterr()
    assert main(["table", "--params", str(moved / "post.json"), "--select", "C", "--out",
                 str(tmp_path / "t.json"), "--quiet"]) == 0
    shutil.copy(d / "cal_b.json", moved / "cal_a.json")                    # same name, other content
    rc = main(["table", "--params", str(moved / "post.json"), "--select", "C", "--out",
               str(tmp_path / "t2.json"), "--quiet"])
    assert rc == 2 and "not the calibration this posterior was sampled from" in capsys.readouterr().err
    (moved / "cal_a.json").unlink()
    rc = main(["table", "--params", str(moved / "post.json"), "--select", "C", "--out",
               str(tmp_path / "t3.json"), "--quiet"])
    assert rc == 2 and "nor beside the posterior" in capsys.readouterr().err
