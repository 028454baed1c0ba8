"""The measure stage end to end on synthetic photos with known truth.

One folder, one `vpcalib measure` run: five rendered chord photos (markers
detected), one copy annotated by hand with a landmark outside the image, one
copy with no hand, one copy whose annotation has the wrong keypoint count;
one good photo carries the wrong chord label.
"""
import json
import shutil

import numpy as np
import pytest

from vpcalib.hand import HandGeometry

CHORDS = ("C", "G", "Am", "E", "F")
WRONG = {"chord_002_Am.png": "Dm"}     # a photo labelled with the wrong chord


def _observed_dofs(vis):
    """DOFs the photo shows: the joint's landmark and the next one out are visible."""
    ob = np.zeros((5, 4), bool)
    for i in range(5):
        lv = [bool(vis[1 + 4 * i + k]) for k in range(4)]   # levels 1..4
        ob[i, 0] = ob[i, 1] = lv[0] and lv[1]
        ob[i, 2] = lv[1] and lv[2]
        ob[i, 3] = lv[2] and lv[3]
    return ob


@pytest.fixture(scope="module")
def run(tmp_path_factory, builtin_library):
    import cv2

    from vpcalib.camera import Camera, write_camera
    from vpcalib.chords import select
    from vpcalib.cli import main
    from vpcalib.io import read_json
    from vpcalib.landmarks import write_coco
    from vpcalib.markers import SAT_MIN
    from vpcalib.player import default_player
    from vpcalib.synth import render_synthetic_set

    d = tmp_path_factory.mktemp("measure")
    s = render_synthetic_set(default_player(), select(builtin_library, CHORDS), d / "photos", seed=7,
                             n_board_views=0)
    photos = d / "photos"
    truth = s.truth
    (photos / "truth.json").unlink()          # the stage must not need the truth
    src = truth["photos"][0]
    labels = {p["image"]: WRONG.get(p["image"], p["chord"]) for p in truth["photos"]}
    # a copy annotated by hand (COCO sidecar), one landmark outside the image
    shutil.copy(photos / src["image"], photos / "annotated.png")
    xy = np.asarray(src["landmarks_px"]).copy()
    vis = np.where(src["visible"], 2, 0)
    xy[20] = (1400.0, 30.0)
    vis[20] = 2
    write_coco(photos / "annotated.json", {"annotated.png": (xy, vis)})
    # a photo with no hand markers
    img = cv2.imread(str(photos / src["image"]))
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    img[hsv[..., 1] >= SAT_MIN - 40] = (95, 105, 112)
    cv2.imwrite(str(photos / "nohand.png"), img)
    # an annotation with 20 keypoints
    shutil.copy(photos / src["image"], photos / "badann.png")
    kp = [v for (x, y) in xy[:20] for v in (float(x), float(y), 2)]
    (photos / "badann.json").write_text(json.dumps(
        {"images": [{"id": 1, "file_name": "badann.png"}], "annotations": [{"image_id": 1, "keypoints": kp}]}))
    for name in ("annotated.png", "nohand.png", "badann.png"):
        labels[name] = src["chord"]
    (photos / "labels.csv").write_text("image,chord\n" + "".join(f"{k},{v}\n" for k, v in labels.items()))
    write_camera(d / "camera.json", Camera.from_json(truth["camera"]))
    out = d / "measurements.json"
    rc = main(["measure", str(photos), "--camera", str(d / "camera.json"), "--out", str(out), "--quiet"])
    assert rc == 0
    return dict(truth=truth, doc=read_json(out, "measurements"), by_image={p["image"]: p for p in truth["photos"]})


def _good(run):
    return [p for p in run["doc"]["photos"] if p["image"] in run["by_image"]]


def test_all_good_photos_fitted(run):
    good = _good(run)
    assert len(good) == len(CHORDS) and all(p["status"] == "ok" for p in good)
    for p in good:
        assert p["reproj_rms_px"] < 2.0
        assert p["diagnostics"]["landmark_source"] == "markers"


def test_angles_recovered(run):
    truth_hand = HandGeometry.from_json(run["truth"]["player"]["hand"])
    span = np.degrees(np.asarray(truth_hand.rom_rad[..., 1] - truth_hand.rom_rad[..., 0]))
    err, seen = [], []
    for p in _good(run):
        q = run["by_image"][p["image"]]
        err.append((np.asarray(p["a"]) - np.asarray(q["a"])) * span)
        seen.append(_observed_dofs(q["visible"]))
    err, seen = np.asarray(err), np.asarray(seen)
    # DOFs whose joint and next landmark are in view (the thumb hides behind the neck
    # in most of these views, so its DOFs are mostly set by the weak prior)
    assert np.sqrt(np.mean(err[seen] ** 2)) < 3.0, np.sqrt(np.mean(err[seen] ** 2))
    assert seen.mean() > 0.6


def test_segment_lengths_within_3_percent(run):
    fitted = HandGeometry.from_json(run["doc"]["hand"])
    true = HandGeometry.from_json(run["truth"]["player"]["hand"])
    ratio = np.asarray(fitted.segments_mm) / np.asarray(true.segments_mm)
    assert np.all(np.abs(ratio - 1) < 0.03), ratio
    assert run["doc"]["hand_fit"]["fitted"]
    assert abs(run["doc"]["hand_fit"]["start_hand_length_mm"] - 185.0) < 1e-9   # started 4 % off


def test_fingertip_string_and_fret(run, builtin_library, neck):
    from vpcalib.chords import analyse, select

    n = 0
    for p in _good(run):
        true_chord = run["by_image"][p["image"]]["chord"]
        an = analyse(select(builtin_library, [true_chord])[0], neck)
        for i, tip in enumerate(p["fingertips"]):
            if an.pressed[i] is None:
                continue
            s, fret = an.pressed[i]
            assert tip["pressing"], (p["image"], tip)
            assert (tip["string"], tip["fret"]) == (6 - s, fret), (p["image"], tip)
            n += 1
    assert n >= 12


def test_wrong_chord_label_is_warned(run):
    for p in _good(run):
        warned = any("is the chord label right" in w for w in p["warnings"])
        assert warned == (p["image"] in WRONG), (p["image"], p["warnings"])


def test_bad_inputs_one_message_each(run):
    by = {p["image"]: p for p in run["doc"]["photos"]}
    assert by["nohand.png"]["status"] == "failed" and "no hand" in by["nohand.png"]["message"]
    bad = by["badann.png"]
    assert bad["status"] == "failed" and "badann.json" in bad["message"] and "keypoints" in bad["message"]
    ann = by["annotated.png"]
    assert ann["status"] == "ok" and ann["diagnostics"]["landmark_source"].endswith("annotated.json")
    outside = [w for w in ann["warnings"] if "outside" in w]
    assert len(outside) == 1 and "little_tip" in outside[0]
    assert ann["observed_px"][20] is None and ann["residuals_px"][20] is None


def test_schema_fields(run):
    p = _good(run)[0]
    assert np.asarray(p["a_cov"]).shape == (20, 20) and np.asarray(p["palm_cov"]).shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(np.asarray(p["a_cov"])) > 0)
    assert np.asarray(p["landmarks_cam_mm"]).shape == (21, 3) and p["neck_known"]
    # the fitted 3D landmarks project to the reported pixels
    from vpcalib.camera import Camera

    cam = Camera.from_json(run["doc"]["camera"])
    assert np.allclose(cam.project(np.asarray(p["landmarks_cam_mm"])), np.asarray(p["landmarks_px"]), atol=1e-6)


def test_cli_bad_camera_is_one_line(tmp_path, capsys):
    from vpcalib.cli import main

    (tmp_path / "p.png").write_bytes(b"")
    (tmp_path / "camera.json").write_text("{}")
    rc = main(["measure", str(tmp_path), "--camera", str(tmp_path / "camera.json"), "--out",
               str(tmp_path / "m.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "camera.json" in err and "\n" not in err and not (tmp_path / "m.json").exists()
