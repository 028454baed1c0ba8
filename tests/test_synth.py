"""Synthetic photos: ground truth consistent with the core and with the pixels."""
import json

import cv2
import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.chords import analyse, load_library, select
from vpcalib.core.hand import forward_kinematics
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.player import default_player, save_player
from vpcalib.photos.camera import Camera, Pose
from vpcalib.photos.markers import MARKER_RADIUS_MM, MARKERS, TONE_SPLIT_V, classify_hsv, order_finger
from vpcalib.photos.synth import read_truth, render_chord_photo, render_synthetic_set

CHORDS = ["C", "G", "Am"]


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    lib = select(load_library("builtin"), CHORDS)
    return render_synthetic_set(default_player(), lib, d, seed=3, n_board_views=2)


def _photo(synth, k):
    ph = synth.truth["photos"][k]
    img = cv2.imread(str(synth.out_dir / ph["image"]))
    return ph, img


def test_truth_file_and_images(synth):
    truth = read_truth(synth.out_dir / "truth.json")      # schema-validated
    # the default rig: two views of each chord's pose, <shot>.view<N>.png
    assert [p["chord"] for p in truth["photos"]] == [c for c in CHORDS for _ in range(2)]
    assert [p["view"] for p in truth["photos"]] == ["top", "side"] * len(CHORDS)
    for p in truth["photos"]:
        assert p["image"] == f"{p['shot']}.view{['top', 'side'].index(p['view'])}.png"
    top, side = truth["photos"][0::2], truth["photos"][1::2]
    assert all(t["a"] == s["a"] and t["pose"] != s["pose"] for t, s in zip(top, side))
    # the side view sees the thumb behind the neck, the top view mostly not
    def thumb(ps):
        return np.mean([p["visible"][1:5] for p in ps])

    assert thumb(side) > 0.9 and thumb(side) > thumb(top)
    assert all(len(p["neck_markers_visible"]) >= 4 for p in truth["photos"])
    assert truth["pose_source"] == "energy_minimum"
    for ph in truth["photos"] + truth["board_photos"]:
        img = cv2.imread(str(synth.out_dir / ph["image"]))
        assert img is not None and img.shape == (960, 1280, 3)
    assert truth["player"]["name"] == default_player().name


def test_truth_geometry_consistent_with_core(synth):
    truth, neck = synth.truth, NeckGeometry()
    cam = Camera.from_json(truth["camera"])
    player = default_player()
    lib = {p.id: p for p in select(load_library("builtin"), CHORDS)}
    for ph in truth["photos"]:
        lm = np.array(ph["landmarks_mm"])
        fk = np.asarray(forward_kinematics(np.array(ph["a"]), np.array(ph["palm"]), player.hand))
        np.testing.assert_allclose(fk, lm, atol=1e-6)
        pose = Pose.from_json(ph["pose"])
        np.testing.assert_allclose(pose.apply(lm), np.array(ph["landmarks_cam_mm"]), atol=1e-6)
        np.testing.assert_allclose(cam.project(lm, pose), np.array(ph["landmarks_px"]), atol=1e-6)
        # the true pose holds the chord: each pressing fingertip on its target
        t = analyse(lib[ph["chord"]], neck).targets
        press = np.asarray(t.press) > 0
        tips = lm[[4, 8, 12, 16, 20]]
        assert np.linalg.norm(tips[press] - np.asarray(t.tip_mm)[press], axis=1).max() < 1.5
        assert sum(ph["visible"]) >= 8


def test_markers_drawn_where_truth_says(synth):
    """Pixels at each fully visible landmark have its marker's colour class and
    tone; their centroid lies within 0.75 px of the truth (x, y)."""
    cam = Camera.from_json(synth.truth["camera"])
    n_checked = 0
    for k in range(len(CHORDS)):
        ph, img = _photo(synth, k)
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        cls = classify_hsv(hsv)
        uv = np.array(ph["landmarks_px"])
        zc = np.array(ph["landmarks_cam_mm"])[:, 2]
        yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
        for i, m in enumerate(MARKERS):
            r = cam.fx * MARKER_RADIUS_MM / zc[i]
            near = (xx - uv[i, 0]) ** 2 + (yy - uv[i, 1]) ** 2
            if ph["visible_fraction"][i] >= 0.999 and ph["visible"][i]:
                core = near <= (0.5 * r) ** 2
                assert np.mean(cls[core] == m.colour_class) > 0.9, (ph["chord"], m.name)
                v = np.median(hsv[..., 2][core])
                assert (v >= TONE_SPLIT_V) == (m.tone == "light"), (ph["chord"], m.name, v)
                blob = (near <= (r + 2.5) ** 2) & (cls == m.colour_class)
                c = np.array([xx[blob].mean(), yy[blob].mean()])
                assert np.linalg.norm(c - uv[i]) < 0.75, (ph["chord"], m.name, c, uv[i])
                n_checked += 1
            elif ph["visible_fraction"][i] == 0.0 and 2 < uv[i, 0] < 1277 and 2 < uv[i, 1] < 957:
                # hidden: its colour must not show at its centre
                x, y = np.rint(uv[i]).astype(int)
                assert cls[y, x] != m.colour_class or not ph["visible"][i]
                assert not ph["visible"][i]
    assert n_checked >= 15


def test_chain_rule_orders_visible_fingers(synth):
    """The markers' identification rule (hue, tone, chain) on the true positions."""
    n = 0
    for ph in synth.truth["photos"]:
        uv = np.array(ph["landmarks_px"])
        for f in range(5):
            idx = [1 + 4 * f + j for j in range(4)]
            if not all(ph["visible"][i] for i in idx):
                continue
            deep = [uv[i] for i in idx if MARKERS[i].tone == "deep"]
            light = [uv[i] for i in idx if MARKERS[i].tone == "light"]
            got = order_finger(uv[0], deep, light)
            for i in idx:
                np.testing.assert_allclose(got[MARKERS[i].level], uv[i])
            n += 1
    assert n >= 1


def test_render_deterministic(synth):
    ph = synth.truth["photos"][0]
    cam = Camera.from_json(synth.truth["camera"])
    args = (np.array(ph["landmarks_mm"]), Pose.from_json(ph["pose"]), cam)
    a = render_chord_photo(*args, rng=np.random.default_rng(5))
    b = render_chord_photo(*args, rng=np.random.default_rng(5))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.visible, b.visible)
    np.testing.assert_allclose(a.landmarks_px, np.array(ph["landmarks_px"]), atol=1e-9)


def test_cli_with_player_file(tmp_path, synth, capsys):
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.player import Player

    base = default_player()
    p = Player("big-hand", 196.0, hand_from_length(196.0),
               base.params.replace(a0=np.clip(np.asarray(base.params.a0) + 0.05, 0, 1)))
    save_player(p, tmp_path / "player.json")
    out = tmp_path / "set"
    rc = main(["synth", "--player", str(tmp_path / "player.json"), "--select", ",".join(CHORDS),
               "--board-views", "0", "--views", "top", "--out", str(out), "--quiet"])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["player"]["hand_length_mm"] == 196.0 and len(truth["photos"]) == 3   # --views top
    # the bigger hand's segments are longer: index proximal phalanx (MCP 5 -> PIP 6)
    seg = lambda ph: np.linalg.norm(np.subtract(ph["landmarks_mm"][6], ph["landmarks_mm"][5]))  # noqa: E731
    assert seg(truth["photos"][0]) == pytest.approx(seg(synth.truth["photos"][0]) * 196.0 / 178.0, rel=1e-6)
    (tmp_path / "bad.json").write_text('{"format": "vpcalib.player", "version": 1}')
    rc = main(["synth", "--player", str(tmp_path / "bad.json"), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and "bad.json" in err and "Traceback" not in err


def test_marker_colours_classify_apart_from_scene():
    """Each marker colour falls in its own class; skin, neck, frets, strips in none."""
    from vpcalib.photos import synth

    cols = np.array([[m.bgr for m in MARKERS]], np.uint8)
    for gain in (0.85, 1.0, 1.1):
        c = np.clip(cols.astype(float) * gain, 0, 255).astype(np.uint8)
        hsv = cv2.cvtColor(c, cv2.COLOR_BGR2HSV)
        assert classify_hsv(hsv)[0].tolist() == [m.colour_class for m in MARKERS]
        light = hsv[0, :, 2] >= TONE_SPLIT_V
        assert light.tolist() == [m.tone == "light" for m in MARKERS]
    scene = np.array([[synth.SKIN_BGR, synth._FRETBOARD_BGR, synth._HEADSTOCK_BGR, synth._BODY_BGR,
                       synth._FRET_BGR, synth._STRING_BGR, synth._BG_BGR, (235, 238, 240)]], np.uint8)
    assert (classify_hsv(cv2.cvtColor(scene, cv2.COLOR_BGR2HSV)) == -1).all()
