"""Calibration on synthetic ground truth: recovery, held-out prediction, files, bad input."""
import copy
import json

import numpy as np
import pytest

import vpcalib.calibration as cal
from vpcalib.core._jax import jnp
from vpcalib.core.chords import load_library, select
from vpcalib.core.errors import InputError
from vpcalib.core.params import load_params, paper
from vpcalib.core.player import default_player

TRAIN = ["C", "G", "D", "Am", "Em", "E", "A", "Dm", "F", "Bm", "C7", "G7"]
HOLD = ["A7", "D7", "E7", "Fmaj7"]
NOISE_DEG = 1.5


def _measurements(player, noise_deg, seed):
    # train and held-out chords generated separately: two batch sizes, each
    # shared with the fit (12) and the held-out prediction (4), so each
    # solver program compiles once for the whole file.
    lib = load_library("builtin")
    m1 = cal.synthetic_measurements(player, select(lib, TRAIN), noise_deg, seed)
    m2 = cal.synthetic_measurements(player, select(lib, HOLD), noise_deg, seed + 1)
    return dict(m1, photos=m1["photos"] + m2["photos"])


@pytest.fixture(scope="module")
def player():
    return default_player()


@pytest.fixture(scope="module")
def noisy(player):
    meas = _measurements(player, NOISE_DEG, 0)
    hold = cal.holdout_indices(meas, HOLD)
    prob = cal.build_problem(meas, None, exclude=hold)
    res = cal.fit(prob)
    return dict(meas=meas, hold=hold, prob=prob, res=res)


def test_heldout_padded_to_the_training_size_gives_the_same_predictions(noisy):
    # the demo pads the held-out batch to the fit's size so that one compiled
    # solve serves both; each chord is solved on its own, so the minima agree
    n_fit = noisy["prob"].n_photos
    assert n_fit > len(HOLD)
    a = cal.evaluate_holdout(noisy["meas"], noisy["hold"], noisy["res"].params, paper())
    b = cal.evaluate_holdout(noisy["meas"], noisy["hold"], noisy["res"].params, paper(), batch_size=n_fit)
    assert len(b["photos"]) == len(HOLD)
    for ra, rb in zip(a["photos"], b["photos"]):
        assert ra["chord"] == rb["chord"]
        np.testing.assert_allclose(rb["a_pred"], ra["a_pred"], atol=1e-8)
    assert b["summary"]["rms_deg_vs_truth"] == pytest.approx(a["summary"]["rms_deg_vs_truth"], abs=1e-6)


def test_player_differs_clearly_from_paper(player, noisy):
    # the premise: other a0, weights off by factors 3-5 (alpha 0.3, beta 3, distal gamma 5)
    tt = noisy["prob"].pack(player.params)
    names = noisy["prob"].theta_names
    logw = {n: v for n, v in zip(names, tt) if n.startswith("log_")}
    assert abs(logw["log_alpha[hand]"]) > np.log(3) - 1e-9 and abs(logw["log_beta[hand]"]) > np.log(3) - 1e-9
    assert np.max(np.abs(np.asarray(player.params.a0) - np.asarray(paper().a0))) >= 0.1


def test_noisy_recovery_of_a0_on_determined_dofs(player, noisy):
    res, prob = noisy["res"], noisy["prob"]
    assert res.converged
    tt = prob.pack(player.params)
    a0 = [k for k, n in enumerate(prob.theta_names) if n.startswith("a0[")]
    # determined: Laplace sd <= 0.025 (normalised), so 0.05 is >= 2 sd
    det = [k for k in a0 if res.std_errors[k] <= 0.025]
    assert len(det) >= 10
    err = np.abs(res.theta[det] - tt[det])
    assert np.max(err) < 0.05, dict(zip([prob.theta_names[k] for k in det], err))
    # the Laplace errors are honest: standardised errors of all a0 are O(1)
    z = (res.theta[a0] - tt[a0]) / res.std_errors[a0]
    assert np.sqrt(np.mean(z ** 2)) < 2.0
    # weights: the clearly determined log-factors within 3 sd of the truth
    for k, n in enumerate(prob.theta_names):
        if n.startswith("log_") and res.determinability[k]["status"] == "determined":
            assert abs(res.theta[k] - tt[k]) < 3.0 * res.std_errors[k] + 1e-6, n


def test_heldout_chords_predicted_within_3deg_and_better_than_paper(noisy):
    ho = cal.evaluate_holdout(noisy["meas"], noisy["hold"], noisy["res"].params, paper())
    s = ho["summary"]
    assert s["n"] == len(HOLD)
    assert s["rms_deg_vs_truth"] < 3.0
    # the paper preset is clearly worse on the same chords
    assert s["rms_deg_vs_truth_reference"] > 3.0 * s["rms_deg_vs_truth"]
    assert s["rms_deg_vs_truth_reference"] > 3.0


def test_determinability_report_flags_weak_parameters(noisy):
    det = noisy["res"].determinability
    status = {d["name"]: d["status"] for d in det}
    assert set(status.values()) <= {"determined", "weak", "prior"}
    # a fingertip weight hardly changes the angles once tips are pinned
    assert status["log_eta[hand]"] != "determined"
    assert status["a0[thumb.cmc_abd]"] == "determined"
    # a weak parameter stays near its prior instead of drifting
    prob, res = noisy["prob"], noisy["res"]
    for k, d in enumerate(det):
        if d["status"] == "prior":
            assert abs(res.theta[k] - float(prob.prior_mean[k])) < 2.0 * d["prior_sd"]


def test_noise_free_recovers_truth_to_machine_precision(player):
    meas = _measurements(player, 0.0, 3)
    hold = cal.holdout_indices(meas, HOLD)
    prob = cal.build_problem(meas, {"prior": {"scale": 0.0}}, exclude=hold)
    res = cal.fit(prob)
    tt = prob.pack(player.params)
    assert res.loss < 1e-14
    det = np.array([d["ratio"] < 0.75 for d in res.determinability])
    assert det.sum() >= 25
    assert np.max(np.abs(res.theta[det] - tt[det])) < 1e-7


def test_log_posterior_matches_outer_loss(noisy):
    res = noisy["res"]
    prob = res.problem
    theta = jnp.asarray(res.theta)
    lp = float(cal.log_posterior(theta, prob))
    assert lp == pytest.approx(-0.5 * res.loss, rel=1e-9)
    assert float(cal.log_posterior(theta.at[0].set(1.5), prob)) == -np.inf  # a0 outside [0, 1]
    params = prob.unpack(theta)
    assert np.allclose(np.asarray(params.a0), np.asarray(res.params.a0))
    assert len(prob.theta_names) == theta.shape[0]


def test_gauge_is_fixed_and_invariance_holds(noisy):
    prob = noisy["prob"]
    # the gauge weight gamma[index MCP flexion] never moves
    assert not any(n == "log_gamma[j1]" for n in prob.theta_names)
    assert float(noisy["res"].params.gamma[1, 1]) == float(prob.ref.gamma[1, 1])
    # and scaling all weights leaves the minimiser unchanged (why the gauge is needed)
    p = noisy["res"].params
    q = p.replace(alpha=p.alpha * 7, beta=p.beta * 7, gamma=p.gamma * 7, eta=p.eta * 7,
                  palm_kappa=p.palm_kappa * 7)
    t = prob.targets
    ya = cal.predict(p, t, prob.hand).y
    yb = cal.predict(q, t, prob.hand).y
    assert np.max(np.abs(ya - yb)) < 1e-7


def test_cli_writes_valid_calibration_and_table_reads_it(noisy, tmp_path):
    from vpcalib.cli.main import main
    from vpcalib.core.io import read_json, write_json

    mpath = tmp_path / "measurements.json"
    write_json(mpath, noisy["meas"], "measurements")
    before = mpath.read_bytes()
    out = tmp_path / "calibration.json"
    rc = main(["calibrate", str(mpath), "--out", str(out), "--holdout", ",".join(HOLD), "--quiet"])
    assert rc == 0
    assert mpath.read_bytes() == before
    doc = read_json(out, "calibration")
    assert doc["convergence"]["converged"]
    assert len(doc["residuals"]) == len(TRAIN)
    assert doc["holdout"]["summary"]["rms_deg_vs_truth"] < 3.0
    assert doc["measurements"]["sha256"]
    params = load_params(str(out))
    assert np.allclose(np.asarray(params.a0), np.asarray(noisy["res"].params.a0), atol=1e-9)
    # `vpcalib table --params calibration.json` uses the player's hand it carries
    tpath = tmp_path / "table.json"
    assert main(["table", "--params", str(out), "--select", HOLD[0], "--out", str(tpath), "--quiet"]) == 0
    table = read_json(tpath, "pose_table")
    assert np.allclose(np.asarray(table["hand"]["segments_mm"]),
                       np.asarray(noisy["prob"].hand.segments_mm))
    prob2 = cal.load_problem(out)
    assert prob2.theta_names == noisy["res"].problem.theta_names
    assert float(cal.log_posterior(prob2.theta_hat, prob2)) == pytest.approx(-0.5 * noisy["res"].loss,
                                                                            rel=1e-6)


def test_config_sharing_changes_the_layout(noisy):
    cfg = {"sharing": {"alpha": "finger", "eta": "fixed", "gamma": "joint"}}
    prob = cal.build_problem(noisy["meas"], cfg, exclude=noisy["hold"])
    names = prob.theta_names
    assert "log_alpha[index]" in names and "log_alpha[hand]" not in names
    assert not any(n.startswith("log_eta") for n in names)
    assert "log_gamma[index.mcp_flex]" not in names  # the gauge
    assert "log_gamma[index.pip_flex]" in names
    with pytest.raises(InputError, match="sharing"):
        cal.make_config({"sharing": {"alpha": "galaxy"}})


# ---------------------------------------------------------------- bad input

def _bad(noisy, fn):
    m = copy.deepcopy(noisy["meas"])
    fn(m)
    return m


def test_one_chord_is_a_clear_error(noisy):
    m = _bad(noisy, lambda m: m.update(photos=[p for p in m["photos"] if p["chord"] == "C"]))
    with pytest.raises(InputError, match="at least 2"):
        cal.build_problem(m)


def test_unknown_chord_is_a_clear_error(noisy):
    m = _bad(noisy, lambda m: m["photos"][3].update(chord="Xsus13"))
    with pytest.raises(InputError, match=r"not in the chord library") as e:
        cal.build_problem(m, path="m.json")
    assert "$.photos[3].chord" in str(e.value)


def test_nan_in_measurement_is_a_clear_error(noisy, tmp_path):
    from vpcalib.cli.main import main

    def poke(m):
        m["photos"][2]["a"][1][2] = float("nan")

    m = _bad(noisy, poke)
    with pytest.raises(InputError, match="NaN") as e:
        cal.build_problem(m)
    assert "$.photos[2].a" in str(e.value)
    # through the CLI: exit 2, no output written
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(m))  # json writes NaN as a bare token
    out = tmp_path / "cal.json"
    assert main(["calibrate", str(p), "--out", str(out), "--quiet"]) == 2
    assert not out.exists()


def test_failed_photos_are_skipped_with_a_warning(noisy):
    k = noisy["hold"][0]

    def fail(m):
        m["photos"][k] = {"image": "x.png", "chord": "A7", "status": "failed", "message": "no hand"}

    warns = []
    prob = cal.build_problem(_bad(noisy, fail), exclude=noisy["hold"][1:], warnings=warns)
    assert prob.n_photos == len(TRAIN)
    assert "A7" not in prob.info.chord_ids
    assert any("skipped" in w and "no hand" in w for w in warns)


def test_jaxopt_adjoint_gives_the_same_jacobian_and_fit(noisy):
    # jaxopt's custom_fixed_point stays a working path (`vpcalib calibrate
    # --adjoint jaxopt`): the same outer Jacobian as the structured VJP
    prob = noisy["prob"]
    res = noisy["res"]
    prob_j = cal.build_problem(noisy["meas"], None, exclude=noisy["hold"], adjoint="jaxopt")
    assert prob_j.info != prob.info                     # a different compiled program
    y = cal.solve_minima(res.theta, prob)
    j_s = np.asarray(cal.jacobian_at(jnp.asarray(res.theta), y, prob))
    j_j = np.asarray(cal.jacobian_at(jnp.asarray(res.theta), y, prob_j))
    assert np.any(j_s != 0)
    np.testing.assert_allclose(j_j, j_s, rtol=0, atol=1e-8 * np.max(np.abs(j_s)))
    with pytest.raises(InputError, match="adjoint"):
        cal.build_problem(noisy["meas"], None, exclude=noisy["hold"], adjoint="unrolled")


def test_theta_layout_packs_unpacks_and_round_trips_through_json(noisy, player, tmp_path):
    from vpcalib.calibration.layout import ThetaLayout

    prob, res = noisy["prob"], noisy["res"]
    lay = prob.layout
    assert lay.names == prob.theta_names and lay.size == len(res.theta)
    assert set(lay.kinds) == {"a0", "log_weight", "palm_offset"}
    assert [n.startswith("log_") for n in lay.names] == list(lay.log_mask)
    # unpack then pack is the identity on θ
    np.testing.assert_allclose(lay.pack(lay.unpack(res.theta)), res.theta, rtol=0, atol=1e-12)
    # the stored layout reads back to the same map, and recovery uses it without solving
    doc = cal.result_document(res, noisy["meas"], holdout_photos=noisy["hold"])
    back = ThetaLayout.from_json(json.loads(json.dumps(doc["theta"]["layout"])), prob.ref)
    assert back.names == lay.names and back.kinds == lay.kinds
    for f in ("a0", "alpha", "beta", "gamma", "eta", "palm_kappa", "palm_offset"):
        np.testing.assert_array_equal(np.asarray(getattr(back.unpack(res.theta), f)),
                                      np.asarray(getattr(res.params, f)))
    old = copy.deepcopy(doc)
    del old["theta"]["layout"]                        # a file from before the layout was stored
    assert cal.layout_of_document(old).names == lay.names
    bad = copy.deepcopy(doc)
    bad["theta"]["names"] = bad["theta"]["names"][::-1]
    with pytest.raises(InputError, match="layout"):
        cal.layout_of_document(bad)


def test_a_model_that_gives_up_the_fingertips_is_flagged(noisy):
    """The synthetic calibration presses every chord it was fitted to and keeps its parameters off
    their bounds: usable, no warning. The same θ with the fingertip weight at its lower bound (what
    the 60 real guitar photos of sixty players drove the fit to) explains angles without pressing:
    not usable, in calibration.json (every calibrate stage writes it) and in the report."""
    from dataclasses import replace

    from vpcalib.report.build import goodness_numbers

    res, meas = noisy["res"], noisy["meas"]
    lib = {p.id: p for p in load_library("builtin")}
    positions = [lib[c] for c in TRAIN]
    good = cal.result_document(res, meas)
    assert good["usability"]["usable"] and good["usability"]["n_chords"] == len(TRAIN)
    assert cal.usability_warnings(good["usability"]) == []
    prob = res.problem
    k = list(prob.theta_names).index("log_eta[hand]")
    theta = np.array(res.theta, float)
    theta[k] = float(np.asarray(prob.lower)[k])
    bad = replace(res, theta=theta, params=prob.unpack(theta))
    unpressed = cal.unpressed_chords(bad, positions)
    assert len(unpressed) >= len(TRAIN) // 2 and all("misses its target" in u["message"] for u in unpressed)
    assert cal.parameters_at_bounds(bad) == ["log_eta[hand] (lower)"]
    doc = cal.result_document(bad, meas)
    assert not doc["usability"]["usable"] and len(doc["usability"]["unpressed"]) >= len(TRAIN) // 2
    assert {u["id"] for u in doc["usability"]["unpressed"]} <= set(TRAIN)
    w = cal.usability_warnings(doc["usability"])
    assert len(w) == 2 and "does not press" in w[0] and "log_eta[hand] (lower)" in w[1]
    assert all(x in doc["warnings"] for x in w)
    shown = goodness_numbers(doc)
    assert "does not press" in shown["calibrate's warnings"]
    misfit = shown.get("WARNING: calibration")            # said once in the report, not twice
    assert misfit is None or misfit not in shown["calibrate's warnings"]


def _refit(meas, hold):
    res = cal.fit(cal.build_problem(meas, None, exclude=hold))
    return cal.result_document(res, meas, holdout_photos=hold)


def test_synthetic_calibration_fits_its_measurements(noisy):
    from vpcalib.calibration.goodness import N_WORST

    # the synthetic noise is drawn from the measurements' own covariance: χ²/dof near 1
    doc = cal.result_document(noisy["res"], noisy["meas"], holdout_photos=noisy["hold"])
    fq = doc["fit_quality"]
    assert fq["verdict"] == "fits" and fq["likely_cause"] is None
    assert 0.5 < fq["angles"]["per_dof"] < 2.0 and 0.5 < fq["palm"]["per_dof"] < 2.0
    assert fq["angles"]["per_dof"] <= fq["angles"]["limit_per_dof"]
    assert 0 < fq["p_eff"] <= len(noisy["res"].theta)
    assert fq["outliers"] == [] and len(fq["worst"]) == N_WORST
    assert cal.misfit_warning(fq) is None
    assert not any("NOT fit" in w for w in doc["warnings"])


def _perturbed(noisy, ks):
    # each angle moved by 10 of its own sd: far beyond the stated noise
    m = copy.deepcopy(noisy["meas"])
    for k in ks:
        p = m["photos"][k]
        sd = np.sqrt(np.diag(np.asarray(p["a_cov"], float))).reshape(5, 4)
        p["a"] = np.clip(np.asarray(p["a"], float) + 10 * sd, 0.0, 1.0).tolist()
    return m


@pytest.mark.parametrize("how", ["angles", "labels"])
def test_misfit_photos_fail_the_check_and_are_named(noisy, how):
    if how == "angles":
        ks = [2, 5]
        m = _perturbed(noisy, ks)
    else:
        ks = [1, 4]                                   # G <-> Em: both training chords
        m = copy.deepcopy(noisy["meas"])
        a, b = (m["photos"][k] for k in ks)
        a["chord"], b["chord"] = b["chord"], a["chord"]
    assert not set(ks) & set(noisy["hold"])
    doc = _refit(m, noisy["hold"])
    fq = doc["fit_quality"]
    assert fq["verdict"] == "misfit"
    bad = {m["photos"][k]["image"] for k in ks}
    assert {o["image"] for o in fq["outliers"]} == bad
    assert {w["image"] for w in fq["worst"][:2]} == bad
    assert fq["likely_cause"]["code"] == "wrong_labels"
    assert fq["std_errors_understated_by"] > 1.5
    line = next(w for w in doc["warnings"] if "NOT fit" in w)
    assert all(name in line for name in bad) and "understated" in line


def test_cli_warns_on_a_misfit_and_the_report_shows_it(noisy, tmp_path, capsys, monkeypatch):
    from vpcalib.cli.main import main
    from vpcalib.core.io import read_json, write_json
    from vpcalib.report.build import goodness_numbers, write_documents

    ks = [2, 5]
    m = _perturbed(noisy, ks)
    mpath = tmp_path / "measurements.json"
    write_json(mpath, m, "measurements")
    out = tmp_path / "calibration.json"
    capsys.readouterr()
    rc = main(["calibrate", str(mpath), "--out", str(out), "--holdout", ",".join(HOLD), "--quiet"])
    assert rc == 3                                    # a misfit is told and flagged, not refused
    cap = capsys.readouterr()
    assert "WARNING: the calibrated model does NOT fit" in cap.err
    assert all(m["photos"][k]["image"] in cap.err for k in ks)
    assert "MISFIT" in cap.out and " ok" not in cap.out
    # the WARNING lines are the document's own warnings, each once, the worst photos after them
    stored = [w for w in read_json(out, "calibration")["warnings"] if "NOT fit" in w]
    assert len(stored) == 1 and cap.err.count(f"WARNING: {stored[0]}\n") == 1
    assert cap.err.index(stored[0]) < cap.err.index("worst-fitting photos:")
    # the report's headline lines (a whole report solves and draws for ~30 s)
    html_path, _ = write_documents(tmp_path / "rep", "r", [], [], goodness_numbers(read_json(out, "calibration")))
    html = html_path.read_text()
    assert "does NOT fit the measurements" in html and m["photos"][2]["image"] in html
    assert "MISFIT" in html
    # `vpcalib table --params` says it again where the table is made
    assert main(["table", "--params", str(out), "--select", "C", "--out", str(tmp_path / "t.json"), "--quiet"]) == 3
    assert "this calibration does not fit its measurements" in capsys.readouterr().err
    # `vpcalib sample` warns where it reads the calibration (the chain itself is not run here)
    import vpcalib.cli.sample as sample_cli

    def stop(*a, **k):
        raise InputError("stopped before sampling")

    monkeypatch.setattr(sample_cli, "sample_posterior", stop)
    capsys.readouterr()
    assert main(["sample", str(out), "--out", str(tmp_path / "post.h5"), "--quiet"]) == 2
    assert "the posterior of this calibration is overconfident" in capsys.readouterr().out


def test_within_chord_scatter_is_chi2_of_its_dof():
    # photos of one chord drawn from their own (unequal) covariances: χ²/dof has mean 1, sd √(2/dof)
    import types

    from vpcalib.calibration.goodness import _within_chord

    rng = np.random.default_rng(0)
    ids = ["A", "B", "C"] * 4
    vals = []
    for _ in range(100):
        covs = [(lambda m: m @ m.T + 1e-4 * np.eye(20))(rng.normal(size=(20, 20)) * rng.uniform(0.01, 0.1))
                for _ in ids]
        w = np.stack([np.linalg.cholesky(np.linalg.inv(c)).T for c in covs])     # W Σ Wᵀ = I
        mean = {c: rng.uniform(0.2, 0.8, 20) for c in "ABC"}
        a = np.stack([rng.multivariate_normal(mean[c], cv) for c, cv in zip(ids, covs)])
        prob = types.SimpleNamespace(info=types.SimpleNamespace(chord_ids=tuple(ids)), a_hat=a, w_a=w)
        q = _within_chord(types.SimpleNamespace(problem=prob))
        assert q["dof"] == 20 * 9
        vals.append(q["per_dof"])
    sd = np.sqrt(2 / (20 * 9))
    assert abs(np.mean(vals) - 1) < 4 * sd / np.sqrt(len(vals))
    assert 0.7 * sd < np.std(vals) < 1.3 * sd


def test_a_second_calibrate_into_the_same_out_is_refused(noisy, tmp_path, capsys, locked_by_another_process):
    """Two `vpcalib calibrate` runs writing one --out both fitted and said "wrote": while one holds
    the output's lock, another is refused in one line (exit 2), before it fits, writing nothing."""
    from vpcalib.cli.main import main
    from vpcalib.core.io import write_json

    mpath = tmp_path / "measurements.json"
    # a failed photo: a warning the run would print, were it not refused
    meas = dict(noisy["meas"], photos=noisy["meas"]["photos"] + [
        {"image": "gone.png", "chord": "C", "status": "failed", "message": "gone.png: no hand found"}])
    write_json(mpath, meas, "measurements")
    out = tmp_path / "calibration.json"
    capsys.readouterr()
    with locked_by_another_process(out) as pid:
        rc = main(["calibrate", str(mpath), "--out", str(out)])
        cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert f"another vpcalib process ({pid}@" in err[0] and "is writing this calibration" in err[0]
    assert "iter" not in cap.err and not out.exists()


def test_cli_says_a_non_converged_fit_even_quiet(noisy, tmp_path, capsys, monkeypatch):
    """An outer fit stopped before converging: exit 3 and a WARNING line that says so, with
    --quiet too (the exit status alone said nothing)."""
    import dataclasses

    import vpcalib.calibration as cal
    from vpcalib.cli.main import main
    from vpcalib.core.io import write_json

    mpath = tmp_path / "measurements.json"
    write_json(mpath, noisy["meas"], "measurements")
    real_fit = cal.fit

    def stopped(problem, **kw):
        return dataclasses.replace(real_fit(problem, **kw), converged=False, message="iteration cap (3)")

    monkeypatch.setattr(cal, "fit", stopped)
    capsys.readouterr()
    rc = main(["calibrate", str(mpath), "--out", str(tmp_path / "c.json"), "--holdout", ",".join(HOLD), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 3 and err.count("WARNING: outer fit did not converge: iteration cap (3)") == 1, err
