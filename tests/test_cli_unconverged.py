"""`vpcalib sample` and `vpcalib summarize` on a chain that is NOT converged: the chain and the
summary are written, the exit status is 3 (docs/cli.md: done but flagged; it was 0) and one line
on stderr says why and how to run the chain longer. A converged chain exits 0. Plain-numpy
Gaussian chains (emcee), no calibration is fitted: fast."""
import json
import re
from types import SimpleNamespace

import numpy as np

from vpcalib.cli.main import main
from vpcalib.core.io import read_json

NAMES = ["log_gamma[j2]", "a0[x]"]


def _chain(path, steps, tau_factor=50.0, check_every=20):
    from vpcalib.sampling.chain import SamplerSettings, run_chain

    lp = lambda t: -0.5 * np.sum(t * t, axis=1)  # noqa: E731
    meta = {"calibration": {"path": str(path.parent / "cal.json"), "fingerprint": "x"}}
    return run_chain(lp, np.random.default_rng(0).normal(size=(8, 2)), path,
                     SamplerSettings(max_steps=steps, check_every=check_every, tau_factor=tau_factor,
                                     seed=1, progress=False), names=NAMES, metadata=meta)


def test_summarize_a_chain_not_converged_writes_it_and_exits_3(tmp_path, capsys):
    _chain(tmp_path / "c.h5", 60)
    rc = main(["summarize", str(tmp_path / "c.h5"), "--out", str(tmp_path / "s.json")])
    cap = capsys.readouterr()
    assert rc == 3, cap.err
    doc = read_json(tmp_path / "s.json", "posterior_summary")
    assert doc["convergence"]["converged"] is False and f"wrote {tmp_path / 's.json'}" in cap.out
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vpcalib summarize: NOT converged"), err
    assert f"vpcalib sample {tmp_path / 'cal.json'} --out {tmp_path / 'c.h5'} --resume --steps " in err[0], err
    c = doc["convergence"]
    assert int(re.search(r"--steps (\d+)", err[0]).group(1)) >= max(120, c["tau_factor"] * c["tau_max"])


def test_summarize_a_converged_chain_exits_0(tmp_path, capsys):
    rep = _chain(tmp_path / "c.h5", 4000, tau_factor=10.0, check_every=100)
    assert rep.converged, rep.message
    assert main(["summarize", str(tmp_path / "c.h5"), "--out", str(tmp_path / "s.json")]) == 0
    assert capsys.readouterr().err == ""


def test_sample_a_chain_not_converged_writes_it_and_exits_3(tmp_path, capsys, monkeypatch):
    # the command's own lines around a stand-in sampler (the chain above, the CLI's settings)
    import vpcalib.cli.sample as sample_cli

    (tmp_path / "cal.json").write_text(json.dumps({}))
    monkeypatch.setattr(sample_cli, "load_calibration", lambda path: SimpleNamespace(doc={}))
    monkeypatch.setattr(sample_cli, "sample_posterior",
                        lambda calib, out, settings, **kw: _chain(tmp_path / "c.h5", settings.max_steps))
    rc = main(["sample", str(tmp_path / "cal.json"), "--out", str(tmp_path / "c.h5"), "--steps", "60",
               "--quiet"])
    cap = capsys.readouterr()
    assert rc == 3, cap.err
    assert "NOT converged" in cap.out and f"wrote {tmp_path / 'c.h5'}" in cap.out
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vpcalib sample: ") and "NOT converged" in err[0], err
    assert "--resume --steps " in err[0] and "then summarize it again" in err[0], err
    assert int(re.search(r"--steps (\d+)", err[0]).group(1)) >= 120


def test_the_fix_for_a_chain_that_barely_moves_asks_for_at_most_ten_times_its_length():
    """A τ estimate of a stuck chain asked for tens of millions of steps in one line; the fix asks
    for at most MAX_STEP_GROWTH x the stored steps and says what the τ would need."""
    from vpcalib.posterior.summary import MAX_STEP_GROWTH, not_converged_fix

    line = not_converged_fix("cal.json", "c.h5", 400, tau_max=2.0e5)
    assert f"--resume --steps {MAX_STEP_GROWTH * 400} " in line and "asks for about 12500000 steps" in line
    line = not_converged_fix("cal.json", "c.h5", 400, tau_max=20.0)       # 1250 steps: asked as it is
    assert "--steps 1250 " in line and "barely moves" not in line
    assert "--steps 800 " in not_converged_fix("cal.json", "c.h5", 400, tau_max=None)
