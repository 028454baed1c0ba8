"""The report: figures titled with units and captions; HTML self-contained; PDF page per figure.

The full report of a real pipeline run is checked in tests/test_demo.py; here
the figure functions get small hand-made documents and the report is built
from a pose table alone (the motion stage's figures, the others listed as
not available).
"""
import base64
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from vpcalib.report import build as R

ROOT = Path(__file__).resolve().parent.parent


def _axes_have_units(fig):
    for ax in fig.axes:
        if ax.name == "3d" or not ax.get_visible() or not ax.axison:
            continue
        for lab in (ax.get_xlabel(), ax.get_ylabel()):
            assert lab and "(" in lab and ")" in lab, f"axis label without units: {lab!r}"


def _fake_measurements(hand, n=4, seed=0):
    from vpcalib.core.hand import forward_kinematics

    rng = np.random.default_rng(seed)
    photos = []
    for k in range(n):
        lm = np.asarray(forward_kinematics(np.full((5, 4), 0.4), np.array([60.0 + 10 * k, 0, 40, 0, 0, 0]), hand))
        px = 400 + 3 * lm[:, :2]
        obs = px + rng.normal(0, 1.0, px.shape)
        res = np.linalg.norm(obs - px, axis=1)
        photos.append({"image": f"p{k}.png", "chord": ["C", "G", "Am", "D"][k % 4], "status": "ok",
                       "a": rng.uniform(0.2, 0.8, (5, 4)).tolist(), "landmarks_px": px.tolist(),
                       "observed_px": [None if i == 4 else obs[i].tolist() for i in range(21)],
                       "residuals_px": [None if i == 4 else float(res[i]) for i in range(21)],
                       "reproj_rms_px": float(np.sqrt(np.mean(res ** 2)))})
    return {"format": "vpcalib.measurements", "version": 1, "hand": hand.to_json(), "photos": photos}


def test_measurement_figures(hand):
    meas = _fake_measurements(hand, n=7)
    figs = R.photo_overlays(meas, photos_dir=None)
    assert len(figs) == 2                          # 6 photos a figure
    for fig, title, cap in figs:
        assert title and cap and "\n" not in cap
        _axes_have_units(fig)
        R._plt().close(fig)
    fig, title, cap = R.reprojection_residuals(meas)
    _axes_have_units(fig)
    assert "median" in cap
    R._plt().close(fig)


def test_a_large_folder_shows_its_worst_fitting_photos(hand):
    """Beyond max_photos, the overlays are the worst fits relative to the hand's size, worst
    first, and the titles and caption say so (they used to be the first photos of the folder)."""
    meas = _fake_measurements(hand, n=9)
    for i, p in enumerate(meas["photos"]):
        p["reproj_rms_px"] = [3.0, 1.0, 9.0, 2.0, 8.0, 0.5, 7.0, 4.0, 0.2][i]
    figs = R.photo_overlays(meas, photos_dir=None, max_photos=4)
    assert len(figs) == 1
    fig, title, cap = figs[0]
    shown = [ax.get_title().split()[0] for ax in fig.axes if ax.get_title()]
    ph = meas["photos"]
    size = [np.linalg.norm(np.ptp(np.asarray(p["landmarks_px"]), axis=0)) for p in ph]
    worst = sorted(range(9), key=lambda i: -ph[i]["reproj_rms_px"] / size[i])[:4]
    assert shown == [ph[i]["image"] for i in worst]
    assert "Worst-fitting photos 1-4 of 9" in title and "the 5 others fit better" in cap
    R._plt().close(fig)


def test_angle_and_recovery_figures(hand):
    meas = _fake_measurements(hand, n=4)
    ph = meas["photos"]
    rng = np.random.default_rng(1)
    pred = lambda p: (np.asarray(p["a"]) + rng.normal(0, 0.02, (5, 4))).tolist()  # noqa: E731
    cal = {"hand": hand.to_json(), "measurements": {"document": meas},
           "residuals": [{"image": p["image"], "chord": p["chord"], "a_pred": pred(p)} for p in ph[:3]],
           "holdout": {"photos": [{"image": ph[3]["image"], "chord": ph[3]["chord"], "a_pred": pred(ph[3])}]}}
    fig, title, cap = R.angles_measured_vs_predicted(cal)
    _axes_have_units(fig)
    assert "held out" in " ".join(t.get_text() for t in fig.axes[0].get_legend().get_texts())
    R._plt().close(fig)
    P = 6
    rec = {"names": [f"a0[index.j{k}]" for k in range(P)], "theta": np.linspace(0, 1, P),
           "se": np.full(P, 0.05), "truth": np.linspace(0, 1, P) + 0.01, "determined": np.arange(P) < 4,
           "within_2se": 1.0, "a0_rms_deg": 0.9, "q025": np.linspace(0, 1, P) - 0.1,
           "q975": np.linspace(0, 1, P) + 0.1}
    fig, title, cap = R.parameter_recovery_figure(rec)
    _axes_have_units(fig)
    assert "100 %" in cap
    R._plt().close(fig)


def test_compress_png_keeps_image():
    import io

    from PIL import Image

    plt = R._plt()
    fig, ax = plt.subplots()
    ax.imshow(np.random.default_rng(0).random((60, 80)))
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    small = R.compress_png(buf.getvalue())
    assert len(small) <= len(buf.getvalue())
    a = Image.open(io.BytesIO(buf.getvalue()))
    b = Image.open(io.BytesIO(small))
    assert a.size == b.size


@pytest.fixture(scope="module")
def table_report(tmp_path_factory, builtin_library, hand, neck):
    from vpcalib.core.chords import select
    from vpcalib.core.io import write_json
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table

    d = tmp_path_factory.mktemp("rep")
    tab = build_table(select(builtin_library, ["C", "G"]), paper(), hand, neck)
    write_json(d / "table.json", tab, "pose_table")
    return R.build_report(d / "out", table=d / "table.json", progression="C:0.5 G:0.5")


def test_report_from_table_only(table_report):
    res = table_report
    sections = {f.section for f in res.figures}
    assert any("gallery" in s for s in sections) and any("Transitions" in s for s in sections)
    text = res.html.read_text()
    # Sections without input are said to be missing, visibly.
    assert text.count("stage not available") == len(res.skipped) >= 3
    assert "measurements" in text
    # Self-contained: every image is an embedded PNG that decodes, one per figure.
    srcs = re.findall(r"<img src='([^']+)'", text)
    assert len(srcs) == len(res.figures)
    for s in srcs:
        assert s.startswith("data:image/png;base64,")
        assert base64.b64decode(s.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    for f in res.figures:
        assert f.title and f.caption and html_escape(f.title) in text
    # PDF: a title page and one page per figure.
    pdf = res.pdf.read_bytes()
    assert pdf.startswith(b"%PDF")
    assert len(re.findall(rb"/Type\s*/Page\b", pdf)) == len(res.figures) + 1


def html_escape(s):
    import html

    return html.escape(s)


def test_report_renders_in_chromium(table_report):
    sys.path.insert(0, str(ROOT / "scripts"))
    from check_report_browser import check_html, find_chromium

    if find_chromium() is None:
        pytest.fail("chromium is not installed: apt-get install -y chromium (scripts/check_report_browser.py)")
    res = check_html(table_report.html)
    assert res.ok, res.missing
    assert res.n_images == len(table_report.figures)


def test_cli_report_needs_input(tmp_path, capsys):
    from vpcalib.cli.main import main

    assert main(["report", "--out", str(tmp_path / "r")]) == 2
    assert "--measurements" in capsys.readouterr().err


def test_a_progression_chord_not_in_the_table_is_bad_input(table_report, tmp_path, capsys):
    """report --progression with a chord the table lacks: exit 2, one line, no report written
    (it dropped the motion section, printed it twice and exited 0)."""
    from vpcalib.cli.main import main

    table = table_report.html.parent.parent / "table.json"
    rc = main(["report", "--table", str(table), "--progression", "C:1 Zz:1", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "'Zz' is not in the pose table" in err[0]
    assert not (tmp_path / "r").exists()


def test_a_progression_chord_under_a_frame_is_bad_input(table_report, tmp_path, capsys):
    """report --progression with a chord shorter than one frame of the motion figures: refused up
    front as `vpcalib animate` refuses it (exit 2, one line, no report), where it built the report
    with the motion section 'not available' and exited 0."""
    from vpcalib.cli.main import main
    from vpcalib.report.build import MOTION_FPS

    table = table_report.html.parent.parent / "table.json"
    short = 0.5 / MOTION_FPS
    rc = main(["report", "--table", str(table), "--progression", f"C:1 G:{short:g}", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "'G'" in err[0] and "under one frame" in err[0]
    assert not (tmp_path / "r").exists()


def test_a_second_report_into_the_same_folder_is_refused(table_report, tmp_path, capsys,
                                                        locked_by_another_process):
    """Two `vpcalib report` runs into one folder both said "wrote" (the last one published): while
    one holds the folder's lock (core.io.output_lock, as `vpcalib sample` its chain's), another is
    refused in one line (exit 2) and publishes nothing; --study reports take the same lock."""
    from vpcalib.cli.main import main

    table = table_report.html.parent.parent / "table.json"
    out = tmp_path / "r"
    with locked_by_another_process(out) as pid:
        for argv in (["report", "--table", str(table), "--out", str(out)],
                     ["report", "--study", str(tmp_path / "summary.json"), "--out", str(out)]):
            if "--study" in argv:
                _study_summary(tmp_path / "summary.json")
            rc = main(argv)
            cap = capsys.readouterr()
            err = cap.err.strip().splitlines()
            assert rc == 2 and len(err) == 1, err
            assert f"another vpcalib process ({pid}@" in err[0] and "is writing this report" in err[0]
            assert not out.exists() and "wrote" not in cap.out
            assert not [q for q in tmp_path.iterdir() if ".stage-" in q.name]


def _study_summary(path):
    from vpcalib.core.io import write_json

    write_json(path, {"format": "vpcalib.study_summary", "version": 1, "study": "s.json", "out_dir": str(path.parent),
                      "stages": ["calibrate"], "scheduler": "local", "n_workers": 1, "wall_s": 1.0, "n_players": 0,
                      "n_finished": 0, "players": [], "population": []}, "study_summary")


def test_report_finds_the_photos_where_measure_recorded_them(hand, tmp_path):
    """measurements.json names its photos' folder (photos_dir, relative to the file): the report
    finds them without --photos (it looked beside the file only and drew empty axes), and says
    so in one line where photos are missing."""
    import cv2

    from vpcalib.core.io import write_json

    meas = _fake_measurements(hand, n=2)
    for p in meas["photos"]:
        p["a_cov"] = np.eye(20).tolist()                 # what the schema asks of a fitted photo
    (tmp_path / "shots").mkdir()
    for p in meas["photos"]:
        cv2.imwrite(str(tmp_path / "shots" / p["image"]), np.full((800, 800, 3), 128, np.uint8))
    (tmp_path / "out").mkdir()
    write_json(tmp_path / "out" / "m.json", dict(meas, photos_dir="../shots"), "measurements")
    said = []
    R.build_report(tmp_path / "rep", measurements=tmp_path / "out" / "m.json", progress=said.append)
    assert not [s for s in said if "not found" in s], said
    write_json(tmp_path / "out" / "m.json", meas, "measurements")          # a file without photos_dir
    said.clear()
    R.build_report(tmp_path / "rep2", measurements=tmp_path / "out" / "m.json", progress=said.append)
    assert [s for s in said if "2 of 2 photos not found" in s and "--photos DIR" in s], said
