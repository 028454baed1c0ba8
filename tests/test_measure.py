"""The measure stage end to end on synthetic photos with known truth.

One folder, one `vpcalib measure` run: five chord shots rendered by the default
two-camera rig (``<shot>.view0.png`` from above the fretboard,
``<shot>.view1.png`` from low on the treble side; markers detected, each shot
fitted jointly over its views), one copy of a view annotated by hand with a
landmark outside the image, one copy with no hand, one copy whose annotation
has the wrong keypoint count; one shot carries the wrong chord label.
"""
import json
import shutil

import numpy as np
import pytest

from vpcalib.core.hand import LANDMARK_NAMES, HandGeometry
from vpcalib.photos.camera import Camera

CHORDS = ("C", "G", "Am", "E", "F")
WRONG = {"chord_002_Am.view0.png": "Dm"}     # a shot (both views) labelled with the wrong chord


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

    from vpcalib.cli.main import main
    from vpcalib.core.chords import select
    from vpcalib.core.io import read_json
    from vpcalib.core.player import default_player
    from vpcalib.photos.camera import write_camera
    from vpcalib.photos.landmarks import write_coco
    from vpcalib.photos.markers import SAT_MIN
    from vpcalib.photos.synth import render_synthetic_set

    d = tmp_path_factory.mktemp("measure")
    s = render_synthetic_set(default_player(), select(builtin_library, CHORDS), d / "photos", seed=7,
                             n_board_views=0)
    photos = d / "photos"
    truth = s.truth
    (photos / "truth.json").unlink()          # the stage must not need the truth
    src = truth["photos"][0]
    wrong_shot = {k.split(".view")[0]: v for k, v in WRONG.items()}
    labels = {p["image"]: wrong_shot.get(p["shot"], p["chord"]) for p in truth["photos"]}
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
    assert rc == 3                                  # partial: nohand.png and badann.png fail
    return {"truth": truth, "doc": read_json(out, "measurements"),
            "by_image": {p["image"]: p for p in truth["photos"]}, "camera": Camera.from_json(truth["camera"])}


def _good(run):
    return [p for p in run["doc"]["photos"] if p["image"] in run["by_image"]]


def _shot_truth(run, p):
    """Truth entries of every view of the shot of measured photo p."""
    shot = run["by_image"][p["image"]]["shot"]
    return [q for q in run["truth"]["photos"] if q["shot"] == shot]


def _angle_errors_deg(run, photos):
    truth_hand = HandGeometry.from_json(run["truth"]["player"]["hand"])
    span = np.degrees(np.asarray(truth_hand.rom_rad[..., 1] - truth_hand.rom_rad[..., 0]))
    return np.asarray([(np.asarray(p["a"]) - np.asarray(run["by_image"][p["image"]]["a"])) * span
                       for p in photos])


def test_all_good_photos_fitted(run):
    good = _good(run)
    assert len(good) == len(CHORDS) and all(p["status"] == "ok" for p in good)
    for p in good:
        # each view: the landmarks the fit kept are within 2 px RMS (a partly hidden
        # marker's off-centre blob, or a mislabelled sliver, is dropped and named)
        for v in [p] + p["diagnostics"]["views"]:
            kept = [r for r, name in zip(v["residuals_px"], LANDMARK_NAMES)
                    if r is not None and name not in (v.get("outliers") or p["diagnostics"]["outliers"])]
            assert len(kept) >= 12 and np.sqrt(np.mean(np.square(kept))) < 2.0, (p["image"], v["image"])
        assert p["diagnostics"]["landmark_source"] == "markers"
        # both views of the shot fitted together, the second one's details alongside
        views = [q["image"] for q in _shot_truth(run, p)]
        assert p["views"] == views and len(views) == 2
        assert [v["image"] for v in p["diagnostics"]["views"]] == views[1:]
    assert not any(p["image"].endswith(".view1.png") for p in run["doc"]["photos"])   # folded into its shot
    assert run["doc"]["photos_dir"] == "photos"        # from the file's folder: the report finds them


def test_angles_recovered(run):
    err = _angle_errors_deg(run, _good(run))
    rms_all = float(np.sqrt(np.mean(err ** 2)))
    # diagnostic only: the DOFs whose joint and next landmark show in some view
    seen = np.asarray([np.any([_observed_dofs(q["visible"]) for q in _shot_truth(run, p)], axis=0)
                       for p in _good(run)])
    print(f"angle RMS all DOFs {rms_all:.2f} deg; in view {np.sqrt(np.mean(err[seen] ** 2)):.2f} deg "
          f"({100 * seen.mean():.0f} % of DOFs), not in view {np.sqrt(np.mean(err[~seen] ** 2)):.2f} deg")
    assert rms_all < 3.0, rms_all          # all 20 DOFs of every photo


def test_one_wrong_landmark_per_shot(run):
    # The detected landmarks of each shot with one landmark moved by 30 px (in one
    # of its two photos, the views in turn), refitted with the measured hand and
    # the true neck poses: all-DOF RMS < 4 deg. Which landmark is moved matters (a
    # fingertip seen in one view only carries its DIP alone), so three random
    # draws per shot.
    from vpcalib import measure as F
    from vpcalib.photos.camera_model import CameraModel

    cam = CameraModel.from_camera(run["camera"])
    hand = HandGeometry.from_json(run["doc"]["hand"])
    rng = np.random.default_rng(2)
    inputs, moved, photos = [], [], []
    for p in _good(run):
        views = [p] + p["diagnostics"]["views"]
        tr = {q["image"]: q for q in _shot_truth(run, p)}
        poses = [tr[v["image"]]["pose"] for v in views]
        xy0 = np.array([[o if o is not None else (np.nan, np.nan) for o in v["observed_px"]] for v in views])
        w = np.isfinite(xy0[..., 0]).astype(float)
        for _ in range(3):
            xy = xy0.copy()
            v = len(moved) % len(views)                      # the views in turn
            idx = [int(rng.choice(np.flatnonzero(w[v] > 0))) if u == v else None for u in range(len(views))]
            xy[v, idx[v]] += (21.2, 21.2)                    # 30 px away
            moved.append(idx)
            photos.append(p)
            inputs.append(F.PhotoInput(xy, w, np.array([q["R"] for q in poses]),
                                       np.array([q["tvec_mm"] for q in poses]), None, 0.0))
    fits = F.fit_many(inputs, hand, cam, F.FitOptions())
    err = _angle_errors_deg(run, [{"image": p["image"], "a": f.a} for p, f in zip(photos, fits)])
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"30-px outlier in every shot: angle RMS all DOFs {rms:.2f} deg; per fit",
          np.sqrt(np.mean(err ** 2, axis=(1, 2))).round(1))
    assert rms < 4.0, rms
    dropped = [f.weights[v, i] < 0.1 for idx, f in zip(moved, fits) for v, i in enumerate(idx) if i is not None]
    assert np.mean(dropped) > 0.9, np.mean(dropped)       # the moved points are recognised and dropped


def test_segment_lengths_within_3_percent(run):
    fitted = HandGeometry.from_json(run["doc"]["hand"])
    true = HandGeometry.from_json(run["truth"]["player"]["hand"])
    ratio = np.asarray(fitted.segments_mm) / np.asarray(true.segments_mm)
    assert np.all(np.abs(ratio - 1) < 0.03), ratio
    assert run["doc"]["hand_fit"]["fitted"]
    assert abs(run["doc"]["hand_fit"]["start_hand_length_mm"] - 185.0) < 1e-9   # started 4 % off


def test_fingertip_string_and_fret(run, builtin_library, neck):
    from vpcalib.core.chords import analyse, select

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
    from vpcalib.photos.camera import Camera

    cam = Camera.from_json(run["doc"]["camera"])
    assert np.allclose(cam.project(np.asarray(p["landmarks_cam_mm"])), np.asarray(p["landmarks_px"]), atol=1e-6)


def test_cli_bad_camera_is_one_line(tmp_path, capsys):
    from vpcalib.cli.main import main

    (tmp_path / "p.png").write_bytes(b"")
    (tmp_path / "camera.json").write_text("{}")
    rc = main(["measure", str(tmp_path), "--camera", str(tmp_path / "camera.json"), "--out",
               str(tmp_path / "m.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "camera.json" in err and "\n" not in err and not (tmp_path / "m.json").exists()


def test_labels_csv_as_a_spreadsheet_saves_it(tmp_path):
    """A byte-order mark, ';' as the separator, CRLF, a blank line, a capitalised header, a path."""
    from vpcalib.core.errors import InputError
    from vpcalib.measure.folder import label_for, read_labels

    (tmp_path / "labels.csv").write_bytes("\ufeffImage;Chord\r\nIMG_1.jpg;C\r\n\r\nsub/IMG_2.jpg; Am \r\n".encode())
    labels, src = read_labels(tmp_path, None)
    assert labels == {"IMG_1.jpg": "C", "IMG_2.jpg": "Am"} and src.endswith("labels.csv")
    # the camera's IMG_1.JPG listed as img_1.jpg, for measure, annotate and locate alike
    assert label_for(labels, "IMG_1.jpg") == "C" and label_for(labels, "img_2.JPG") == "Am"
    assert label_for(labels, "IMG_3.jpg") == ""
    assert label_for({"IMG_4": "G"}, "IMG_4.HEIC") == "G"                # listed without its ending
    # a name made on macOS (NFD: "e" + a combining accent) and the same name typed (NFC: one "é")
    import unicodedata

    from vpcalib.photos.image_io import by_name_key, name_key

    mac, typed = unicodedata.normalize("NFD", "Akkord é 1.jpg"), "Akkord é 1.jpg"
    assert mac != typed and label_for({typed: "Em"}, mac) == "Em" and label_for({mac: "Em"}, typed) == "Em"
    keyed = by_name_key({typed: 1})
    assert keyed.get(name_key(mac)) == 1 and keyed.get(name_key("Akkord e 1.jpg")) is None
    assert by_name_key({mac: 1}).get(name_key(typed)) == 1
    (tmp_path / "labels.csv").write_text("image,chord\nIMG_1.jpg,Am\nIMG_2.jpg,C\nIMG_1.jpg,C\n")
    with pytest.raises(InputError, match="IMG_1.jpg is labelled twice") as e:
        read_labels(tmp_path, None)
    assert e.value.field == "line 4"
    (tmp_path / "labels.csv").write_text("IMG_1.jpg,C\n")
    with pytest.raises(InputError, match="header 'image,chord'"):
        read_labels(tmp_path, None)


def test_labels_csv_and_json_that_disagree_are_refused(tmp_path):
    """Both default label files in a folder: used where they agree (names matched as photos are),
    refused with both named where they do not (one of them used to win without a word)."""
    from vpcalib.core.errors import InputError
    from vpcalib.measure.folder import read_labels

    (tmp_path / "labels.csv").write_text("image,chord\nIMG_1.jpg,C\nIMG_2.jpg,Am\n")
    (tmp_path / "labels.json").write_text('{"img_1.JPG": "C", "IMG_2": "Am"}')
    labels, src = read_labels(tmp_path, None)
    assert labels == {"IMG_1.jpg": "C", "IMG_2.jpg": "Am"} and src.endswith("labels.csv")
    (tmp_path / "labels.json").write_text('{"IMG_1.jpg": "C", "IMG_2.jpg": "A"}')
    with pytest.raises(InputError, match=r"labels.csv and labels.json label 1 photo\(s\) differently "
                                         r"\(e.g. IMG_2.jpg: 'Am' against 'A'\)") as e:
        read_labels(tmp_path, None)
    assert f"--labels {tmp_path / 'labels.csv'}" in e.value.fix          # works from any folder
    (tmp_path / "labels.json").write_text('{"img_1.JPG": "C", "img_2.JPG": "A"}')   # one photo, two spellings
    with pytest.raises(InputError, match=r"label 1 photo\(s\) differently \(e.g. IMG_2.jpg: 'Am' against 'A'\)"):
        read_labels(tmp_path, None)
    (tmp_path / "labels.json").write_text('{"IMG_1.jpg": "C"}')            # a photo labelled in one only
    with pytest.raises(InputError, match="IMG_2.jpg: 'Am' against 'no label'"):
        read_labels(tmp_path, None)
    labels, src = read_labels(tmp_path, str(tmp_path / "labels.json"))  # the user's choice stands
    assert labels == {"IMG_1.jpg": "C"} and src.endswith("labels.json")


def test_summary_says_why_the_size_is_assumed_by_the_reason_code():
    """The terminal's hand line names the refused neck size where ``hand_fit.reason`` says so,
    whatever the message's wording; without the code, 'no neck contact'."""
    from vpcalib.measure.folder import format_summary
    from vpcalib.measure.player import SCALE_NOT_PINNED

    why = "the contacts on the neck gave a hand 0.27 times the starting one"
    hf = {"fitted": True, "scale_source": "assumed", "hand_length_mm": 185.0, "n_photos": 3,
          "message": f"{why}, reworded; the finger proportions were fitted", "reason": SCALE_NOT_PINNED}
    line = [ln for ln in format_summary({"photos": [], "hand_fit": hf}, "m.json").splitlines() if "hand:" in ln]
    assert len(line) == 1 and line[0].endswith(f"{why}, reworded") and "ASSUMED" in line[0]
    hf = dict(hf, reason="", message="hand size assumed, not pinned by anything; the finger proportions ...")
    line = [ln for ln in format_summary({"photos": [], "hand_fit": hf}, "m.json").splitlines() if "hand:" in ln]
    assert line[0].endswith("no neck contact")


def test_hand_option_picks_the_detectors_hand_and_says_when_it_disagrees(tmp_path, monkeypatch):
    """--hand left/right names the fretting hand: the detector is asked for that hand (with both
    in view it took the other one and mirrored it silently); where the landmarks are still of the
    other hand (the only one found), off a neck, a warning says so."""
    import vpcalib.measure.folder as F
    from vpcalib.photos.landmarks import Landmarks2D

    asked = []
    monkeypatch.setattr(F, "detect_fretting_hand", lambda img, det, **kw: asked.append(kw.get("hand")))
    for hand, want in (("right", "right"), ("left", "left"), ("auto", None)):
        F._landmarks_for(np.zeros((8, 8, 3), np.uint8), tmp_path / "a.jpg", [],
                         F.MeasureOptions(landmarks="detector", hand=hand), None)
        assert asked[-1] == want
    lm = Landmarks2D(np.zeros((21, 2)), np.ones(21), np.ones(21), "detector:mediapipe", handedness="left")
    ph = F._Photo(tmp_path / "a.jpg")
    ph.landmarks = lm
    F._set_hand(ph, "right")
    assert ph.mirrored and any("landmarks are of a left hand" in w and "--hand says right" in w for w in ph.warnings)
    ph = F._Photo(tmp_path / "b.jpg")
    ph.landmarks = lm
    F._set_hand(ph, "left")
    assert not ph.mirrored and not any("landmarks are of" in w for w in ph.warnings)


def test_summary_counts_the_photos_on_a_registered_neck():
    """A folder fitted mostly without its neck said only "12 of 12 photos fitted": the count on a
    neck (where strings, frets and the hand's size come from) is on the first line, and how to
    mark the others' necks on the next."""
    from vpcalib.measure.folder import format_summary

    def ph(k, neck):
        return {"image": f"p{k}.jpg", "status": "ok", "neck_known": neck, "reproj_rms_px": 2.0,
                "observed_px": [[0.0, 0.0], [100.0, 100.0]] + [None] * 19, "warnings": []}

    doc = {"photos": [ph(0, True)] + [ph(k, False) for k in range(1, 12)], "hand_fit": {}}
    first, hint = format_summary(doc, "m.json").splitlines()[:2]
    assert first.startswith("wrote m.json: 12 of 12 photos fitted, 1 of them on a registered neck")
    assert "vpcalib annotate" in hint and "_frets.csv" in hint          # and what to do about it
    doc["photos"] = [ph(k, True) for k in range(3)]
    lines = format_summary(doc, "m.json").splitlines()
    assert lines[0] == "wrote m.json: 3 of 3 photos fitted" and not any("annotate" in x for x in lines)


def test_label_mistakes_are_named(tmp_path):
    """Label rows for files that do not exist were ignored silently, and a chord id in another
    spelling got no hint: the rows are listed, and the library's nearest ids suggested."""
    import cv2

    from vpcalib.measure.folder import MeasureOptions, format_summary, measure_folder

    for n in ("IMG_1.jpg", "IMG_2.jpg"):
        cv2.imwrite(str(tmp_path / n), np.full((64, 64, 3), (40, 90, 160), np.uint8))
    (tmp_path / "labels.csv").write_text("image,chord\nimg_1.JPG,c\nIMG_2.jpg,Amm\nIMG_9.jpg,G\nIMG_1.jpeg,C\n")
    doc = measure_folder(tmp_path, None, MeasureOptions(landmarks="annotations"))
    assert doc["labels_unmatched"] == ["IMG_1.jpeg", "IMG_9.jpg"]          # case-insensitive match kept
    by = {p["image"]: p for p in doc["photos"]}
    assert any("'c' is not in the chord library" in w and "did you mean 'C'?" in w for w in by["IMG_1.jpg"]["warnings"])
    assert any("'Amm' is not" in w and "'Am'" in w for w in by["IMG_2.jpg"]["warnings"])
    note = [ln for ln in format_summary(doc, "m.json").splitlines() if "match no photo" in ln]
    assert len(note) == 1 and "2 label row(s)" in note[0] and "IMG_9.jpg" in note[0]


def test_a_coco_file_measure_does_not_read_is_named(tmp_path, capsys):
    import cv2

    from vpcalib.cli.main import main

    cv2.imwrite(str(tmp_path / "a.png"), np.full((64, 64, 3), 90, np.uint8))
    (tmp_path / "test_keypoints.json").write_text(json.dumps({"images": [], "annotations": []}))
    (tmp_path / "notes.json").write_text(json.dumps({"x": 1}))
    main(["measure", str(tmp_path), "--no-detect", "--out", str(tmp_path / "m.json"), "--quiet"])
    err = capsys.readouterr().err
    assert "test_keypoints.json look(s) like COCO annotations" in err and "--annotations test_keypoints.json" in err
    assert "notes.json" not in err
