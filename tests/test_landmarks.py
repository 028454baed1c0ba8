"""Landmarks: marker detection on synthetic photos, COCO-keypoints and CSV import."""
import json

import numpy as np
import pytest

from vpcalib.core.errors import InputError
from vpcalib.photos.landmarks import (
    HIDDEN_WEIGHT,
    detect_markers,
    read_annotations,
    read_coco,
    read_csv,
    write_coco,
)

CHORDS = ("C", "G", "Am", "E")


@pytest.fixture(scope="module")
def photos(tmp_path_factory, builtin_library, neck):
    """Synthetic photos at the default size and noise, hands in a plausible pose
    (the relaxed a0 and the palm-prior mean of each chord: no solver needed)."""
    from vpcalib.core.chords import analyse, select
    from vpcalib.core.energy import palm_prior_mean
    from vpcalib.core.player import default_player
    from vpcalib.photos.synth import IMAGE_SIZE, render_synthetic_set

    player = default_player()
    pos = select(builtin_library, CHORDS)
    poses = [(np.clip(np.asarray(player.params.a0), 0, 1),
              np.asarray(palm_prior_mean(player.params, analyse(p, neck).targets))) for p in pos]
    out = tmp_path_factory.mktemp("synth_landmarks")
    s = render_synthetic_set(player, pos, out, seed=3, n_board_views=0, poses=poses)
    assert tuple(s.truth["image_size"]) == IMAGE_SIZE
    return s


def test_detection_accuracy_and_missing(photos):
    import cv2

    errs = []
    for p, path in zip(photos.truth["photos"], photos.chord_images):
        lm = detect_markers(cv2.imread(str(path)))
        true = np.asarray(p["landmarks_px"])
        vis = np.asarray(p["visible"])
        found = lm.weight > 0
        # never invented: a landmark found must have some marker there
        assert np.all(np.asarray(p["visible_fraction"])[found] > 0.0)
        # every landmark the truth calls visible is found ...
        assert not np.any(vis & ~found), np.flatnonzero(vis & ~found)
        # ... and those not found are listed as missing
        assert set(lm.missing) == set(np.flatnonzero(~found))
        assert np.all(np.isnan(lm.xy_px[~found]))
        errs += list(np.linalg.norm(lm.xy_px[found & vis] - true[found & vis], axis=1))
    errs = np.asarray(errs)
    assert len(errs) > 40
    assert np.median(errs) < 1.0, np.median(errs)
    assert np.percentile(errs, 90) < 2.0


def test_no_hand_gives_all_missing(photos):
    import cv2

    img = cv2.imread(str(photos.chord_images[0]))
    from vpcalib.photos.markers import SAT_MIN

    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    img[hsv[..., 1] >= SAT_MIN - 40] = (95, 105, 112)        # paint the markers out
    lm = detect_markers(img)
    assert lm.n_present == 0 and len(lm.missing) == 21
    assert not np.any(np.isfinite(lm.xy_px))


def _kp(xy, vis):
    return [v for (x, y), f in zip(xy, vis) for v in (float(x), float(y), int(f))]


def test_coco_round_trip_and_visibility(tmp_path):
    rng = np.random.default_rng(0)
    xy = rng.uniform(50, 900, (21, 2))
    vis = np.full(21, 2)
    vis[4] = 0
    vis[7] = 1
    write_coco(tmp_path / "a.json", {"p1.png": (xy, vis)}, {"p1.png": (1280, 960)})
    s = read_coco(tmp_path / "a.json")
    lm = s.points["p1.png"]
    assert not s.errors
    assert lm.missing == [4]
    assert np.allclose(lm.xy_px[vis > 0], xy[vis > 0])          # no pixel offset applied
    assert lm.weight[7] == HIDDEN_WEIGHT and lm.weight[0] == 1.0


def test_coco_wrong_keypoint_count_fails_only_that_image(tmp_path):
    xy = np.zeros((21, 2)) + 100
    doc = {"images": [{"id": 1, "file_name": "good.png"}, {"id": 2, "file_name": "bad.png"}],
           "annotations": [{"image_id": 1, "keypoints": _kp(xy, [2] * 21)},
                           {"image_id": 2, "keypoints": _kp(xy[:17], [2] * 17)}]}
    (tmp_path / "ann.json").write_text(json.dumps(doc))
    s = read_annotations(tmp_path / "ann.json")
    assert "good.png" in s.points and "bad.png" not in s.points
    msg = s.errors["bad.png"]
    assert "ann.json" in msg and "$.annotations[1].keypoints" in msg and "17 keypoints" in msg
    assert "\n" not in msg


def test_coco_not_coco_is_one_input_error(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"images": []}))
    with pytest.raises(InputError) as e:
        read_coco(tmp_path / "x.json")
    assert "x.json" in str(e.value) and "annotations" in str(e.value)


def test_landmark_outside_image_is_dropped_with_warning(tmp_path):
    xy = np.full((21, 2), 300.0)
    xy[8] = (1500.0, 20.0)
    write_coco(tmp_path / "a.json", {"p.png": (xy, [2] * 21)})
    lm = read_coco(tmp_path / "a.json").points["p.png"].clipped_to((1280, 960), "p.png")
    assert lm.missing == [8]
    assert len(lm.warnings) == 1 and "index_tip" in lm.warnings[0] and "outside the 1280x960" in lm.warnings[0]


def test_from_detector_names_the_learned_detector_alone():
    from vpcalib.photos.landmarks import Landmarks2D

    xy = np.full((21, 2), 300.0)
    xy[8] = (1500.0, 20.0)
    det, ann = (Landmarks2D(xy, np.ones(21), np.ones(21), s) for s in ("detector:mediapipe", "annotations.json"))
    assert det.from_detector and not ann.from_detector
    # the out-of-view point's warning follows it
    assert "the detector's guess" in det.clipped_to((1280, 960)).warnings[0]
    assert "check that coordinates are pixels" in ann.clipped_to((1280, 960)).warnings[0]


def test_csv_import(tmp_path):
    rows = ["image,landmark,x,y,visibility", "a.png,0,10,20,2", "a.png,index_tip,30.5,40,2",
            "b.png,wrist,1,2", "b.png,99,1,2,2"]
    (tmp_path / "l.csv").write_text("\n".join(rows) + "\n")
    s = read_csv(tmp_path / "l.csv")
    a = s.points["a.png"]
    assert a.n_present == 2 and np.allclose(a.xy_px[8], (30.5, 40.0))
    assert "b.png" in s.errors and "line 5" in s.errors["b.png"] and "'99'" in s.errors["b.png"]
    # as a spreadsheet saves it: byte-order mark, ';' where the decimal mark is a comma, CRLF,
    # a blank line (line numbers still count it)
    (tmp_path / "excel.csv").write_bytes(("\ufeff" + "\r\n".join(
        [r.replace(",", ";").replace("30.5", "30,5") for r in rows[:3]] + ["", "b.png;99;1;2;2"])
        + "\r\n").encode("utf-8"))
    s2 = read_csv(tmp_path / "excel.csv")
    assert np.allclose(s2.points["a.png"].xy_px[8], (30.5, 40.0)) and "line 5" in s2.errors["b.png"]
    # a quoted cell across two lines: the rows after it keep their own line numbers
    (tmp_path / "notes.csv").write_text("image,landmark,x,y,visibility,note\n"
                                        'a.png,0,10,20,2,"two\nlines"\nb.png,99,1,2,2,\n')
    assert "line 4" in read_csv(tmp_path / "notes.csv").errors["b.png"]
    (tmp_path / "bad.csv").write_text("foo,bar\n1,2\n")
    with pytest.raises(InputError) as e:
        read_csv(tmp_path / "bad.csv")
    assert "landmark" in str(e.value) and "header" in str(e.value)


def test_xy_csv_with_a_byte_order_mark(tmp_path):
    from vpcalib.photos.neck_csv import read_xy_csv

    (tmp_path / "p_frets.csv").write_bytes("\ufeff12.5,34\r\n-1,-1\r\n".encode())
    xy = read_xy_csv(tmp_path / "p_frets.csv")
    assert xy.shape == (2, 2) and np.allclose(xy[0], (12.5, 34.0)) and np.isnan(xy[1]).all()
    # read as every text file is: a binary or missing file is refused in one line
    (tmp_path / "bin_frets.csv").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(InputError, match="not a text file"):
        read_xy_csv(tmp_path / "bin_frets.csv")
    with pytest.raises(InputError, match="not found"):
        read_xy_csv(tmp_path / "none_frets.csv")
