"""The posterior's own verdict per parameter against calibrate's Laplace report (fast, no JAX)."""
import numpy as np
import pytest

from vpcalib.posterior.verdict import effective_prior_sd, posterior_verdict, status_of, verdict_warnings

NAMES = ["log_gamma[j2]", "a0[x]"]


def _draws(sds, n=4000, seed=0):
    return np.random.default_rng(seed).normal(size=(n, len(sds))) * np.asarray(sds)


def test_laplace_far_too_narrow_is_flagged():
    # the benchmark's log γ[j2]: Laplace sd 0.34 (ratio 0.23 of a 1.5 prior: "determined"),
    # the chain's sd 1.21 (0.8 of the prior's)
    v = posterior_verdict(_draws([1.21, 0.1]), NAMES, laplace_std=[0.34, 0.1], prior_sd=[1.5, 1.0],
                          laplace_status=["determined", "determined"])
    assert v[0]["flag"] and v[0]["status"] == "prior" and v[0]["laplace_status"] == "determined"
    assert v[0]["laplace_ratio"] == pytest.approx(1.21 / 0.34, rel=0.05)
    assert "calibrate calls it determined" in v[0]["reason"] and "x the Laplace sd" in v[0]["reason"]
    assert not v[1]["flag"] and v[1]["status"] == "determined" and v[1]["reason"] == ""
    w = verdict_warnings(v)
    assert len(w) == 1 and w[0].startswith("log_gamma[j2]: ")


def test_well_matched_chain_is_not_flagged():
    v = posterior_verdict(_draws([0.2, 1.2]), NAMES, laplace_std=[0.2, None], prior_sd=[1.5, 1.3],
                          laplace_status=["determined", "prior"])
    assert [e["flag"] for e in v] == [False, False]
    assert [e["status"] for e in v] == ["determined", "prior"]
    assert v[1]["laplace_ratio"] is None and verdict_warnings(v) == []


def test_wider_than_laplace_but_same_status_is_flagged_by_the_ratio_alone():
    # 3x the Laplace sd, still "determined" against a wide prior
    v = posterior_verdict(_draws([0.3]), NAMES[:1], [0.1], [10.0], ["determined"])
    assert v[0]["status"] == "determined" and v[0]["flag"]
    assert "calibrate calls it" not in v[0]["reason"] and "Laplace sd" in v[0]["reason"]


def test_narrower_than_laplace_is_not_flagged():
    # the chain more sure than calibrate: conservative, not silently wrong
    v = posterior_verdict(_draws([0.05]), NAMES[:1], [0.3], [1.0], ["weak"])
    assert v[0]["status"] == "determined" and not v[0]["flag"]


def test_thresholds_are_calibrates():
    assert [status_of(r) for r in (0.1, 0.249, 0.25, 0.74, 0.75, 2.0)] == \
        ["determined", "determined", "weak", "weak", "prior", "prior"]
    assert effective_prior_sd([2.0], 4.0) == pytest.approx([1.0])
    assert effective_prior_sd([2.0], 0.0) == pytest.approx([2.0])


def test_bad_shapes_refused():
    with pytest.raises(ValueError):
        posterior_verdict(np.zeros((1, 2)), NAMES, [1, 1], [1, 1], ["weak", "weak"])
    with pytest.raises(ValueError):
        posterior_verdict(_draws([1, 1]), NAMES, [1], [1, 1], ["weak", "weak"])
    with pytest.raises(ValueError):
        posterior_verdict(_draws([1, 1]), NAMES, [1, 1], [1, 0], ["weak", "weak"])


def test_summary_of_a_chain_carries_the_verdict_and_validates(tmp_path):
    # a chain (emcee, plain numpy Gaussian, sd 1.2 and 0.1) whose stored Laplace sd is
    # far too small for the first parameter: the summary flags it and only it
    from vpcalib.core.io import validate
    from vpcalib.posterior.summary import format_summary, summarize_chain
    from vpcalib.sampling.chain import SamplerSettings, run_chain

    sd = np.array([1.2, 0.1])
    lp = lambda t: -0.5 * np.sum((t / sd) ** 2, axis=1)  # noqa: E731
    meta = {"calibration": {"path": str(tmp_path / "gone.json"), "fingerprint": "x"},
            "theta_hat": [0.0, 0.0], "laplace_std": [0.3, 0.1], "laplace_status": ["determined", "determined"],
            "prior_sd": [1.5, 1.0]}
    path = tmp_path / "c.h5"
    run_chain(lp, np.random.default_rng(0).normal(size=(8, 2)) * sd, path,
              SamplerSettings(max_steps=400, progress=False, seed=1), names=NAMES, metadata=meta)
    doc = summarize_chain(path)
    validate(doc, "posterior_summary")
    v = [e["verdict"] for e in doc["parameters"]]
    assert v[0]["flag"] and v[0]["laplace_status"] == "determined" and v[0]["status"] in ("weak", "prior")
    assert not v[1]["flag"]
    assert len(doc["warnings"]) == 1 and doc["warnings"][0].startswith("log_gamma[j2]")
    assert "warning: log_gamma[j2]" in format_summary(doc)
    # the report shows the disagreement on top, with the reason
    from vpcalib.core.io import write_json
    from vpcalib.report.build import build_report

    write_json(tmp_path / "post.json", doc, "posterior_summary")
    res = build_report(tmp_path / "rep", posterior=tmp_path / "post.json")
    assert res.numbers["posterior disagrees with calibrate"].startswith("log_gamma[j2]: calibrate calls it")
    assert "posterior disagrees with calibrate" in res.html.read_text()


def test_summary_without_a_reference_has_no_verdict(tmp_path):
    # an old chain (no laplace_status / prior_sd) whose calibration is gone: no verdict, no warning
    from vpcalib.core.io import validate
    from vpcalib.posterior.summary import summarize_chain
    from vpcalib.sampling.chain import SamplerSettings, run_chain

    lp = lambda t: -0.5 * np.sum(t * t, axis=1)  # noqa: E731
    path = tmp_path / "c.h5"
    run_chain(lp, np.random.default_rng(0).normal(size=(8, 2)), path, SamplerSettings(max_steps=100, progress=False),
              names=NAMES, metadata={"calibration": {"path": str(tmp_path / "gone.json"), "fingerprint": "x"}})
    doc = summarize_chain(path)
    validate(doc, "posterior_summary")
    assert doc["warnings"] == [] and all("verdict" not in e for e in doc["parameters"])


def test_status_across_a_threshold_with_matching_sds_is_not_flagged():
    # the demo's a⁰[index.dip_flex]: Laplace 0.24 of the prior's ("determined"), chain 0.26 ("weak"),
    # the two sds within 8 %: reported, not flagged
    v = posterior_verdict(_draws([0.26]), NAMES[:1], [0.24], [1.0], ["determined"])
    assert v[0]["status"] == "weak" and v[0]["laplace_status"] == "determined" and not v[0]["flag"]
    # the same flip with the chain 1.5x the Laplace sd is flagged
    v = posterior_verdict(_draws([0.36]), NAMES[:1], [0.24], [1.0], ["determined"])
    assert v[0]["flag"] and "calibrate calls it determined" in v[0]["reason"]
