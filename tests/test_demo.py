"""The reduced demo end to end: every stage runs, the headline numbers meet the
stage issues' tolerances, every file it writes validates, the report is complete
and renders in Chromium.

Tolerances (stage issues 4-6): camera RMS < 0.5 px; measured joint angles (all DOFs)
within 3 deg RMS of the truth; held-out chords predicted within 3 deg RMS of
their true angles.
"""
import hashlib
import json
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vpcalib.demo.pipeline import STAGES, DemoSettings, run_demo

#: The end-to-end tier: `bash scripts/test.sh -m 'not slow'` skips it; CI runs it.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
CAMERA_RMS_PX = 0.5
ANGLE_RMS_DEG = 3.0
HELDOUT_RMS_DEG = 3.0


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    lines = []
    res = run_demo(out, DemoSettings.small(seed=0), say=lines.append)
    return res, lines


def test_every_stage_ran_with_progress(demo):
    res, lines = demo
    assert [n for n, *_ in res.stages] == list(STAGES)
    bad = [(n, m) for n, st, _, m in res.stages if st != "ok"]
    assert not bad, bad
    for k, name in enumerate(STAGES, 1):
        assert any(ln.startswith(f"[{k}/{len(STAGES)}] {name} ...") for ln in lines), name
    assert not any("stage not available" in ln for ln in lines)


def test_headline_within_stage_tolerances(demo):
    h = demo[0].headline
    assert h.camera_rms_px is not None and h.camera_rms_px < CAMERA_RMS_PX
    assert h.angle_rms_deg is not None and h.angle_rms_deg < ANGLE_RMS_DEG
    assert h.heldout_rms_deg_truth is not None and h.heldout_rms_deg_truth < HELDOUT_RMS_DEG
    # The calibrated model predicts held-out chords better than the paper preset it started from.
    assert h.heldout_rms_deg < h.heldout_rms_deg_reference
    assert h.a0_rms_deg is not None and np.isfinite(h.a0_rms_deg)
    assert h.posterior_converged is not None


def _schema_of(doc):
    fmt = doc.get("format", "") if isinstance(doc, dict) else ""
    return fmt.split(".", 1)[1] if fmt.startswith("vpcalib.") else None


def test_every_file_the_demo_writes_validates(demo):
    from vpcalib.core.io import read_json

    res, _ = demo
    seen = set()
    for p in sorted(res.out_dir.rglob("*.json")):
        name = _schema_of(json.loads(p.read_text()))
        assert name is not None, f"{p} names no vpcalib format"
        read_json(p, name)
        seen.add(name)
    assert {"synth_truth", "camera", "measurements", "calibration", "posterior_summary", "pose_table",
            "frames", "demo_summary"} <= seen
    assert not list(res.out_dir.rglob(".*.tmp"))            # atomic writes left nothing behind


def test_report_has_every_section_and_renders(demo):
    res, _ = demo
    html = Path(res.report_html).read_text()
    for section in ("Measurement", "Calibration", "Parameter recovery", "Posterior", "Chord gallery",
                    "Transitions"):
        assert f"<h2>{section}" in html, section
    assert "stage not available" not in html
    n_img = len(re.findall(r"<img ", html))
    assert n_img >= 10
    sys.path.insert(0, str(ROOT / "scripts"))
    from check_report_browser import check_html, find_chromium

    if find_chromium() is None:
        pytest.fail("chromium is not installed: apt-get install -y chromium")
    chk = check_html(res.report_html)
    assert chk.ok and chk.n_images == n_img, chk.missing
    assert Path(res.files["report_pdf"]).read_bytes().startswith(b"%PDF")


def test_synth_and_camera_are_deterministic_for_a_seed(tmp_path):
    s = replace(DemoSettings.small(seed=3), chords=("C", "G"), board_views=3)
    digests = []
    for k in range(2):
        run_demo(tmp_path / str(k), s, say=lambda m: None, stages=("synth", "camera"))
        files = sorted((tmp_path / str(k) / "photos").rglob("*.png"))
        h = hashlib.sha256()
        for f in files:
            h.update(f.read_bytes())
        cam = json.loads((tmp_path / str(k) / "camera.json").read_text())
        digests.append((len(files), h.hexdigest(), cam["K"], cam["dist"]))
    # two views (top, side) per chord plus the board views
    assert digests[0] == digests[1] and digests[0][0] == 2 * len(s.chords) + s.board_views


def test_cli_rejects_unknown_stage(tmp_path, capsys):
    from vpcalib.cli.main import main

    assert main(["demo", "--out", str(tmp_path), "--stages", "synth,bogus"]) == 2
    assert "bogus" in capsys.readouterr().err
