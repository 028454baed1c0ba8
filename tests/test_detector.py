"""The learned hand detector (vpcalib.photos.detector) on real photos, its retries and back-mapping,
the fretting-hand choice, and the detector path of `vpcalib measure` on a skin-only synthetic set.

Real photos are read from ``../shared/data/real/`` (never copied into the repo).
"""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vpcalib.measure.tip_agreement import half_fret_px, tip_agreement
from vpcalib.photos import detector as detector_module
from vpcalib.photos.detector import (
    DEFAULT_TTA,
    FINGER_TIPS,
    Detection,
    HandDetector,
    MediaPipeDetector,
    box_iou,
    choose_fretting_hand,
    crop_variant,
    detect_fretting_hand,
    detect_over_box,
    first_variant,
    fuse_passes,
    heading_turns,
    landmark_roi_variant,
    make_detection,
    neck_search_variants,
    padded_variant,
    quarter_turn_variant,
    retry_variants,
    rotation_variant,
    tta_detection,
    tta_variants,
    upright_crop_variant,
)
from vpcalib.photos.neck_csv import read_xy_csv


def _real(shared_dir) -> Path:
    return shared_dir / "data" / "real"


# ------------------------------------------------------------------ real hands, 21 annotated points

def test_box_iou_and_half_fret():
    assert box_iou((0, 0, 2, 2), (1, 1, 3, 3)) == pytest.approx(1 / 7)
    assert box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0
    frets = np.array([[0.0, 0], [40, 0], [40.5, 0], [76, 0], [np.nan, np.nan]])
    assert half_fret_px([2.0, 5.0], frets) == pytest.approx(20.0)
    assert half_fret_px([41.0, 0.0], frets) == pytest.approx(17.75)   # the repeated mark is skipped
    assert np.isnan(half_fret_px([0.0, 0.0], frets[:1]))
    ag = tip_agreement([[1.0, 0], [50, 0], [0, 0], [0, 0]], [[0.0, 0], [70, 0], [np.nan, np.nan], [1, 1]], frets)
    assert list(ag.finger) == [0, 1, 3] and list(ag.within) == [True, False, True]
    assert not tip_agreement(None, [[0.0, 0]] * 4, frets).within.any()


def test_hand_photos_landmark_error_and_handedness(shared_dir):
    """Detector points vs the 21 annotated keypoints of 8 real hands, as % of the annotated box
    diagonal. Two Panoptic crops show both hands: the detection compared is the one over the
    annotated box (the accuracy of the points, not of a choice the photo does not ask for)."""
    import cv2

    from vpcalib.photos.landmarks import read_coco

    pct, pct_tta, hand_ok = {}, {}, []
    det = MediaPipeDetector()
    for sub in ("onehand10k", "panoptic"):
        folder = _real(shared_dir) / "hand-photos" / sub
        ann = next(folder.glob("test_*.json"))
        doc = json.loads(ann.read_text())
        names = {im["id"]: im["file_name"] for im in doc["images"]}
        boxes = {names[a["image_id"]]: a["bbox"] for a in doc["annotations"]}
        points = read_coco(ann).points
        for name, lm in sorted(points.items()):
            img = cv2.imread(str(folder / name))
            x, y, w, h = boxes[name]
            box = (x, y, x + w, y + h)
            # the cascade on the original, in its order: the first detector that sees a hand
            # over the annotated box
            d = detect_over_box(img, box)
            assert d is not None, f"{sub}/{name}: no detected hand over the annotated box"
            vis = lm.weight > 0
            err = np.linalg.norm(d.landmarks.xy_px[vis] - lm.xy_px[vis], axis=1)
            pct[f"{sub}/{name}"] = 100 * float(np.mean(err)) / float(np.hypot(w, h))
            # the points measure fits: the TTA passes around that hand
            t = tta_detection(img, d, det, DEFAULT_TTA)
            err_tta = np.linalg.norm(t.landmarks.xy_px[vis] - lm.xy_px[vis], axis=1)
            pct_tta[f"{sub}/{name}"] = 100 * float(np.mean(err_tta)) / float(np.hypot(w, h))
            side = Path(name).stem.rsplit("_", 1)[-1]
            if sub == "panoptic":                    # the crops are named by hand: *_l, *_r
                hand_ok.append(d.handedness == {"l": "left", "r": "right"}[side])
            print(f"{sub}/{name}: mean {np.mean(err):.1f} px = {pct[f'{sub}/{name}']:.1f} % of the box "
                  f"diagonal (after TTA {pct_tta[f'{sub}/{name}']:.1f} %), {d.handedness} hand, score {d.score:.2f}")
    v, v_tta = np.array(list(pct.values())), np.array(list(pct_tta.values()))
    print(f"median {np.median(v):.2f} %, max {np.max(v):.1f} %; after TTA median {np.median(v_tta):.2f} %, "
          f"max {np.max(v_tta):.1f} %")
    assert len(v) == 8
    # measured: median 4.61 %, max 17.8 % (a 67-px box in a 1280x720 Panoptic frame)
    assert np.median(v) <= 6.0 and np.max(v) <= 20.0
    # after TTA (measured): median 4.14 %, max 15.8 %, no photo worse than its first pass
    assert np.median(v_tta) <= np.median(v) and np.max(v_tta) <= 20.0
    assert np.all(v_tta <= v + 0.5)
    assert len(hand_ok) == 4 and all(hand_ok), "handedness must be the person's hand (file name *_l/*_r)"


# ------------------------------------------------------------------ real guitar photos

@pytest.mark.slow
def test_guitar_photos_fretting_hand_found(shared_dir):
    """The fretting hand on 60 real guitar photos: found in >= 85 % (issue 17), and the detected
    fingertips vs the annotated ones (imageN_fingers.csv) within half a fret spacing."""
    import time

    import cv2

    folder = _real(shared_dir) / "guitar-photos"
    paths = sorted(folder.glob("image*.jpg"))
    assert len(paths) == 60
    first = MediaPipeDetector()
    n_first = n_found = 0
    within, ms = [], []
    for p in paths:
        img = cv2.imread(str(p))
        n_first += bool(first.detect(img))
        t0 = time.perf_counter()
        d = detect_fretting_hand(img)
        ms.append(1e3 * (time.perf_counter() - t0))
        if d is None:
            print(f"{p.name}: no hand")
            continue
        n_found += 1
        assert d.landmarks.source == "detector:mediapipe"
        tips = read_xy_csv(p.with_name(p.stem + "_fingers.csv"))
        frets = read_xy_csv(p.with_name(p.stem + "_frets.csv"))
        within += list(tip_agreement(d.landmarks.xy_px[list(FINGER_TIPS)], tips, frets).within)
    print(f"first pass {n_first}/60, with retries {n_found}/60; tips within half a fret "
          f"{100 * np.mean(within):.0f} % of {len(within)}; ms a photo median {np.median(ms):.0f}")
    assert n_first < n_found                       # the retries add photos
    assert n_found >= 0.85 * 60
    assert np.mean(within) >= 0.85        # of the tips on found hands: 88 % of 181 with TTA (81 % of 175 without)


def test_upright_crop_turns_the_hand_up():
    """The second pass's crop: wrist straight below the middle knuckle, the hand centred."""
    rng = np.random.default_rng(4)
    for ang in (0.0, 1.0, 2.5, -2.0):
        xy = rng.uniform(200, 400, (21, 2))
        xy[0] = (300, 300)
        xy[9] = (300 + 80 * np.cos(ang), 300 + 80 * np.sin(ang))
        v = upright_crop_variant(xy, margin=2.0, out_px=256)
        q = v.forward(xy)
        d = q[9] - q[0]
        assert abs(d[0]) < 1e-9 and d[1] < 0                      # knuckle straight above the wrist
        assert np.allclose(0.5 * (q.min(0) + q.max(0)), 127.5)    # centred
        assert np.ptp(q, axis=0).max() == pytest.approx(128.0)    # half the side: margin 2
        assert np.allclose(v.back(q), xy)


def test_blank_noise_and_board_images_have_no_hand():
    """No hand where there is none, after every retry of the cascade (relaxed thresholds included)."""
    import cv2

    from vpcalib.photos.board import BoardSpec, board_image

    rng = np.random.default_rng(0)
    blank = np.full((480, 640, 3), 128, np.uint8)
    noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    board = cv2.cvtColor(board_image(BoardSpec(), 3.0), cv2.COLOR_GRAY2BGR)
    for img in (blank, noise, board):
        assert detect_fretting_hand(img) is None


# ------------------------------------------------------------------ retries: exact back-mapping

def test_variants_map_back_exactly():
    rng = np.random.default_rng(1)
    size = (900, 600)
    pts = rng.uniform([0, 0], [899, 599], (50, 2))
    assert first_variant(size) is None
    big = [first_variant((4000, 3000))] + retry_variants((4000, 3000))
    assert all(max(v.size) <= 1.5 * 1280 for v in big)          # a 12-Mpx photo is detected smaller
    for v in retry_variants(size) + retry_variants((300, 200)) + big + [rotation_variant(size, 17.0, 1.7)]:
        assert np.allclose(v.back(v.forward(pts)), pts, atol=1e-9), v.name
    for v in retry_variants(size):
        if v.name.startswith("rot"):             # the whole turned image lies in the copy
            q = v.forward(np.array([[-0.5, -0.5], [899.5, -0.5], [-0.5, 599.5], [899.5, 599.5]]))
            assert q.min() >= -0.5 - 1e-6 and (q.max(0) <= np.array(v.size) - 0.5 + 1e-6).all(), v.name
    # a crop: its top-left pixel is the copy's top-left pixel
    c = crop_variant(size, (100, 50, 400, 250), 300, "crop")
    assert np.allclose(c.forward([[100.0, 50.0]]), [[0.0, 0.0]])


def test_pixels_land_where_forward_says():
    """cv2.warpAffine and Variant.forward agree: a lone bright pixel of the original lands on the
    copy's pixel forward() names (quarter turns and a half turn move pixels exactly)."""
    img = np.zeros((600, 900, 3), np.uint8)
    img[123, 456] = 255
    for a in (90, -90, 180):
        v = rotation_variant((900, 600), a)
        out = v.apply(img)
        yx = np.argwhere(out[..., 0] == 255)
        assert len(yx) == 1
        assert np.allclose(v.forward([[456.0, 123.0]])[0], yx[0][::-1], atol=1e-9), a


class _DotsDetector:
    """A stand-in detector: the 21 brightest single pixels, found only in a portrait image
    (so only a quarter-turn retry of a landscape photo finds the hand)."""

    name = "dots"

    def detect(self, image_bgr):
        h, w = image_bgr.shape[:2]
        if h <= w:
            return []
        yx = np.argwhere(image_bgr[..., 0] == 255)
        if len(yx) != 21:
            return []
        order = np.argsort(image_bgr[yx[:, 0], yx[:, 1], 1])   # green channel = landmark index
        return [make_detection(yx[order][:, ::-1].astype(float), "left", 0.9, "detector:dots")]


def test_retry_finds_hand_and_maps_points_back():
    img = np.zeros((600, 900, 3), np.uint8)
    rng = np.random.default_rng(2)
    xy = np.stack([rng.choice(900, 21, replace=False), rng.choice(600, 21, replace=False)], 1)
    for k, (x, y) in enumerate(xy):
        img[y, x] = (255, k, 0)
    d = detect_fretting_hand(img, _DotsDetector())
    assert d is not None and d.variant.startswith("rot 90")
    assert np.allclose(d.landmarks.xy_px, xy, atol=1e-9)
    assert np.allclose(d.box_px, (xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()))
    assert detect_fretting_hand(img, _DotsDetector(), retries=False) is None


# ------------------------------------------------------------------ which hand frets

def _hand_at(x0, y0, handedness, score) -> Detection:
    xy = np.column_stack([x0 + np.arange(21) * 2.0, y0 + np.arange(21) * 1.0])
    return make_detection(xy, handedness, score)


def test_choose_fretting_hand():
    strum = _hand_at(500, 400, "right", 0.99)
    fret = _hand_at(100, 100, "left", 0.7)
    assert choose_fretting_hand([]) is None
    assert choose_fretting_hand([strum, fret]) is strum                       # nothing known: the score
    assert choose_fretting_hand([strum, fret], hand="left") is fret           # the player's fretting hand
    assert choose_fretting_hand([strum, fret], neck_box_px=(90, 90, 200, 150)) is fret  # tips on the neck
    assert choose_fretting_hand([strum, fret], neck_box_px=(90, 90, 200, 150), hand="right") is fret
    with pytest.raises(ValueError):
        detect_fretting_hand(np.zeros((10, 10, 3), np.uint8), _DotsDetector(), hand="both")
    with pytest.raises(ValueError):
        make_detection(np.zeros((21, 2)), "Left", 1.0)
    assert isinstance(MediaPipeDetector(), HandDetector) and isinstance(_DotsDetector(), HandDetector)


def test_mediapipe_detector_rejects_bad_images():
    with pytest.raises(ValueError):
        MediaPipeDetector().detect(np.zeros((10, 10), np.uint8))


# ------------------------------------------------------------------ vpcalib measure, detector path

@pytest.mark.slow
def test_skin_only_synthetic_set_through_the_detector(tmp_path, builtin_library):
    """A synthetic set with no markers at all (the hand in skin only) through
    `vpcalib measure --landmarks detector` into measurements.json."""
    import cv2

    from vpcalib.cli.main import main
    from vpcalib.core.chords import select
    from vpcalib.core.io import read_json
    from vpcalib.core.player import default_player
    from vpcalib.photos.camera import Camera, write_camera
    from vpcalib.photos.landmarks import detect_markers
    from vpcalib.photos.synth import RenderSettings, default_camera, render_synthetic_set

    photos = tmp_path / "photos"
    s = render_synthetic_set(default_player(), select(builtin_library, ("C", "G")), photos, seed=0,
                             camera=default_camera((640, 480)), n_board_views=0,
                             settings=RenderSettings(markers=False, views=("top", "side")))
    assert s.truth["render"]["markers"] is False
    for p in s.chord_images:                     # skin only: not one marker to find
        assert detect_markers(cv2.imread(str(p))).n_present == 0
    write_camera(tmp_path / "camera.json", Camera.from_json(s.truth["camera"]))
    out = tmp_path / "measurements.json"
    args = ["measure", str(photos), "--camera", str(tmp_path / "camera.json"), "--out", str(out), "--quiet"]
    rc = main(args + ["--landmarks", "detector"])
    doc = read_json(out, "measurements")
    truth = {p["image"]: p for p in s.truth["photos"]}
    ok = [p for p in doc["photos"] if p["status"] != "failed"]
    failed = [p for p in doc["photos"] if p["status"] == "failed"]
    assert ok, "the detector found no hand in any skin-only photo"
    for p in ok:
        assert p["landmark_source"] == "detector:mediapipe" == p["diagnostics"]["landmark_source"]
        assert p["handedness"] in ("left", "right") and p["neck_known"]
        assert len(p["fingertips"]) == 5
        uv = np.asarray(truth[p["image"]]["landmarks_px"])
        obs = np.asarray([q if q is not None else [np.nan, np.nan] for q in p["observed_px"]], float)
        err = np.nanmedian(np.linalg.norm(obs - uv, axis=1)) / np.hypot(*(uv.max(0) - uv.min(0)))
        print(f"{p['image']}: {p['diagnostics']['detector']['variant']}, median landmark error "
              f"{100 * err:.0f} % of the hand's box diagonal")
    for p in failed:
        assert "\n" not in p["message"] and "no hand found by the hand detector" in p["message"]
    assert rc == (3 if failed else 0)               # 3: partial, the output says which photos failed
    print(f"{len(ok)} of {len(doc['photos'])} entries fitted from the detector; landmarks ms "
          f"{[round(p['diagnostics']['landmarks_ms']) for p in ok]}, fit "
          f"{doc['timing']['fit_ms_per_image']:.0f} ms an image")
    # the same photos by markers alone: no hand anywhere, so no usable photo: exit 2,
    # one line, and the older measurements stay as they were
    before = out.read_bytes()
    assert main(args + ["--landmarks", "markers"]) == 2
    assert out.read_bytes() == before


@pytest.mark.slow
def test_stray_marker_colours_on_a_real_photo_fall_back_to_the_detector(tmp_path, shared_dir):
    """``auto`` on a real photo (no markers) with 21 discs of the marker colours painted at
    random places: enough "markers" that ``auto`` takes them without asking the detector, their
    fit is refused as implausible, and the photo is fitted from the learned detector instead.
    (Before, it was failed: a 5x upscale of image102 alone shows 12 stray blobs of marker colour.)"""
    import cv2

    from vpcalib.measure.folder import CLEAR_MARKER_LANDMARKS, MeasureOptions, measure_folder
    from vpcalib.photos.landmarks import detect_markers
    from vpcalib.photos.markers import MARKERS

    img = cv2.imread(str(_real(shared_dir) / "guitar-photos" / "image111.jpg"))
    h, w = img.shape[:2]
    rng = np.random.default_rng(0)
    for m in MARKERS:
        x, y = rng.uniform(0.03, 0.97) * w, rng.uniform(0.03, 0.97) * h
        cv2.circle(img, (int(x), int(y)), max(3, w // 120), m.bgr, -1)
    cv2.imwrite(str(tmp_path / "painted.png"), img)
    assert detect_markers(img).n_present >= CLEAR_MARKER_LANDMARKS
    opts = MeasureOptions(fit_segments=False)
    markers = measure_folder(tmp_path, None, replace(opts, landmarks="markers"))["photos"][0]
    assert markers["status"] == "failed" and "implausible fit" in markers["message"]
    auto = measure_folder(tmp_path, None, opts)["photos"][0]
    assert auto["status"] != "failed", auto.get("message")
    assert auto["landmark_source"] == "detector:mediapipe"
    assert any("the coloured markers failed the fit" in v for v in auto["warnings"])


# ------------------------------------------------------------------ test-time augmentation

def test_tta_copies_map_back_and_land_where_forward_says():
    """The landmark model's crops and the padded canvas: exact inverse maps, and a lone bright
    pixel lands where forward() says."""
    rng = np.random.default_rng(5)
    pts = rng.uniform([0, 0], [899, 599], (50, 2))
    hand = rng.uniform([300, 200], [500, 400], (21, 2))
    vs = tta_variants((900, 600), hand, 7) + [padded_variant((900, 600), 0.25, a, 0.8) for a in (0, 90, 30)]
    assert [v.name for v in vs[:3]] == ["roi x2.4 mirror", "roi x2", "roi x1.7 mirror"]
    for v in vs:
        assert np.allclose(v.back(v.forward(pts)), pts, atol=1e-9), v.name
    img = np.zeros((600, 900, 3), np.uint8)
    img[123, 456] = 255
    pad = padded_variant((900, 600), 0.25)
    yx = np.argwhere(pad.apply(img)[..., 0] == 255)
    assert pad.size == (1350, 1350) and len(yx) == 1
    assert np.allclose(pad.forward([[456.0, 123.0]])[0], yx[0][::-1])
    with pytest.raises(ValueError):
        tta_variants((900, 600), hand, 8)


def test_landmark_roi_turns_the_hand_up_and_mirrors_it_upright():
    """MediaPipe's tracking crop: the wrist straight below the knuckles, the box of the palm's
    points 1/scale of the side, moved a tenth of its height towards the fingers; mirrored, the hand
    stays upright (and the map stays exactly invertible)."""
    rng = np.random.default_rng(7)
    for ang in (0.3, 2.0, -2.5):
        xy = rng.uniform(200, 400, (21, 2))
        xy[0] = (300, 300)
        u = np.array([np.cos(ang), np.sin(ang)])
        xy[[5, 9, 13]] = (300, 300) + 90 * u + np.outer([-1, 0, 1], 20 * np.array([-u[1], u[0]]))
        for mirrored in (False, True):
            v = landmark_roi_variant(xy, 2.0, mirrored=mirrored, out_px=224)
            q = v.forward(xy)
            assert v.size == (224, 224)
            assert np.allclose(q[9, 0], q[0, 0]) and q[9, 1] < q[0, 1]          # knuckle straight above the wrist
            assert np.allclose(v.back(q), xy, atol=1e-9)
            p = q[[0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18]]
            ext = np.ptp(p, axis=0)
            assert ext.max() == pytest.approx(112.0)                            # half the side at scale 2
            centre = 0.5 * (p.min(0) + p.max(0))
            assert centre[0] == pytest.approx(111.5) and centre[1] == pytest.approx(111.5 + 0.1 * ext[1])
        a, b = (landmark_roi_variant(xy, 2.0, mirrored=m) for m in (False, True))
        assert np.allclose(b.forward(xy)[:, 0], 223 - a.forward(xy)[:, 0])


def test_landmark_model_alone_on_a_real_hand(shared_dir):
    """The landmark model without the palm detector (MediaPipeDetector.detect_crop) on the
    tracking crop of a hand the full pass found: the same hand within a few % of its size; on a
    blank crop: no hand."""
    import cv2

    img = cv2.imread(str(_real(shared_dir) / "guitar-photos" / "image111.jpg"))
    det = MediaPipeDetector()
    first = det.detect(img)
    assert first
    xy = first[0].landmarks.xy_px
    for mirrored in (False, True):
        v = landmark_roi_variant(xy, 2.0, mirrored=mirrored)
        got = det.detect_crop(v.apply(img))
        assert len(got) == 1
        back = v.back(got[0].landmarks.xy_px)
        err = np.median(np.linalg.norm(back - xy, axis=1)) / first[0].diagonal_px
        print(f"mirrored {mirrored}: median {100 * err:.1f} % of the hand's diagonal from the full pass")
        assert err < 0.05
    assert det.detect_crop(np.zeros((224, 224, 3), np.uint8)) == []


def test_fuse_passes_median_and_spread():
    a = np.zeros((21, 2))
    xy, spread = fuse_passes([a, a + [3.0, 4.0], a + 100.0])
    assert np.allclose(xy, [3.0, 4.0]) and np.allclose(spread, 5.0)      # the outlier pass is outvoted
    xy, spread = fuse_passes([a])
    assert np.allclose(xy, a) and np.allclose(spread, 0.0)


def test_neck_heading_turns_the_photo_so_the_neck_points_left():
    """With the neck's direction known, the photo is detected in the quarter turn that shows the
    neck pointing left (as in the photos the detector's settings were chosen on), pixel for
    pixel, and the points are mapped back exactly."""
    img = np.zeros((600, 900, 3), np.uint8)
    rng = np.random.default_rng(3)
    xy = np.stack([rng.choice(900, 21, replace=False), rng.choice(600, 21, replace=False)], 1)
    for k, (x, y) in enumerate(xy):
        img[y, x] = (255, k, 0)
    # the stand-in sees the hand in a portrait copy only: without retries, only the turn finds it
    assert detect_fretting_hand(img, _DotsDetector(), retries=False, tta=0) is None
    d = detect_fretting_hand(img, _DotsDetector(), retries=False, tta=0, neck_heading_px=(0.0, 1.0))
    assert d is not None and d.variant == "turn 270: original"
    assert np.array_equal(d.landmarks.xy_px, xy.astype(float))
    assert d.box_px == (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))
    # a neck already pointing left (within 45 degrees): the photo as it is
    assert detect_fretting_hand(img, _DotsDetector(), retries=False, tta=0, neck_heading_px=(-1.0, 0.9)) is None
    assert [heading_turns((900, 600), h) for h in ((-1, 0), (0, -1), (1, 0), (0, 1))] == [0, 1, 2, 3]
    # the turned copy is np.rot90's, pixel for pixel
    small = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert all(np.array_equal(quarter_turn_variant((7, 5), k).apply(small), np.rot90(small, k)) for k in range(4))
    with pytest.raises(ValueError, match="neck_heading_px"):
        detect_fretting_hand(img, _DotsDetector(), neck_heading_px=(0.0, 0.0))


def test_a_real_photo_turned_is_detected_as_the_photo_itself(shared_dir):
    """A real guitar photo turned by a quarter or half turn, with its neck's direction (from its
    marked frets, turned the same way), gives the original's hand point for point."""
    import cv2

    root = _real(shared_dir) / "guitar-photos"
    img = cv2.imread(str(root / "image132.jpg"))
    frets = read_xy_csv(root / "image132_frets.csv")
    frets = frets[np.all(frets >= 0, axis=1)]
    heading = frets[-1] - frets[0]                  # fret 1 towards the body
    d0 = detect_fretting_hand(img, neck_heading_px=heading)
    assert d0 is not None and not d0.variant.startswith("turn")
    h, w = img.shape[:2]
    # np.rot90's maps, written out (not the detector's own): a direction, and a turned point back
    turns = {1: (lambda d: np.array([d[1], -d[0]]), lambda q: np.column_stack([w - 1 - q[:, 1], q[:, 0]])),
             2: (lambda d: -np.asarray(d), lambda q: np.column_stack([w - 1 - q[:, 0], h - 1 - q[:, 1]]))}
    for k, (turn_dir, back) in turns.items():
        turned = np.ascontiguousarray(np.rot90(img, k))
        d = detect_fretting_hand(turned, neck_heading_px=turn_dir(heading))
        assert d is not None and d.variant.startswith(f"turn {360 - 90 * k}")
        assert np.allclose(back(d.landmarks.xy_px), d0.landmarks.xy_px, atol=1e-6)
        assert d.handedness == d0.handedness and d.tta_found == d0.tta_found


class _BlobsDetector:
    """A stand-in detector for any copy: 21 bright squares, the landmark index in the green
    channel (10 k), each point the centroid of its square (copies resample the squares)."""

    name = "blobs"

    def detect(self, image_bgr):
        import cv2

        b, g = image_bgr[..., 0], image_bgr[..., 1]
        n, lab, _, cent = cv2.connectedComponentsWithStats((b > 127).astype(np.uint8))
        if n - 1 != 21:
            return []
        idx = [int(round(np.median(g[(lab == i) & (b >= 250)]) / 10)) for i in range(1, n)]
        if sorted(idx) != list(range(21)):
            return []
        xy = np.zeros((21, 2))
        xy[idx] = cent[1:]
        return [make_detection(xy, "left", 0.9, "detector:blobs")]


def _blob_image(rng):
    img = np.zeros((600, 900, 3), np.uint8)
    grid = np.array([(x, y) for y in range(3) for x in range(7)], float)
    xy = np.array([350.0, 250.0]) + 24.0 * grid + rng.uniform(-3, 3, (21, 2))
    xy = np.round(xy)
    for k, (x, y) in enumerate(xy.astype(int)):
        img[y - 3:y + 4, x - 3:x + 4] = (255, 10 * k, 0)
    return img, xy


def test_tta_detection_fuses_the_passes():
    """With a detector right on every copy, the fused points are the hand's own, the first
    detection's handedness is kept, and tta=0 gives the first pass unchanged."""
    img, xy = _blob_image(np.random.default_rng(6))
    det = _BlobsDetector()
    first = detect_fretting_hand(img, det, tta=0)
    assert first.variant == "original" and np.allclose(first.landmarks.xy_px, xy)
    assert (first.tta_found, first.tta_run) == (0, 0)
    d = detect_fretting_hand(img, det, tta=3)
    # the first two passes agree on every fingertip: the third is not run
    assert d.variant == "original + tta 2/2" and d.handedness == "left"
    assert (d.tta_found, d.tta_run, d.neck_search) == (2, 2, False)
    assert np.max(np.linalg.norm(d.landmarks.xy_px - xy, axis=1)) < 0.5    # resampled squares' centroids
    assert np.all(d.landmarks.weight > 0.9) and np.allclose(d.landmarks.confidence, 0.9 * d.landmarks.weight)
    assert tta_detection(img, first, det, 0) is first
    # a photo above DOWNSCALE_ABOVE_PX: the passes crop the copy the first pass saw; points mapped
    # back through both maps
    import cv2

    big = cv2.resize(img, None, fx=2.5, fy=2.5, interpolation=cv2.INTER_NEAREST)
    true_big = (xy + 0.5) * 2.5 - 0.5
    d = detect_fretting_hand(big, det, tta=2)
    assert d.variant.startswith("down x") and d.variant.endswith(" + tta 2/2")
    assert np.max(np.linalg.norm(d.landmarks.xy_px - true_big, axis=1)) < 1.5
    # a stand-in that sees the hand only as it is: no pass finds it, the first pass stays
    only = _DotsDetector()
    alone = tta_detection(img, replace(first, variant="x"), only, 2)
    assert alone.variant == "x" and (alone.tta_found, alone.tta_run) == (0, 2)
    assert np.array_equal(alone.landmarks.xy_px, first.landmarks.xy_px)


# ------------------------------------------------------------------ where the palm detector finds nothing

def test_neck_search_crops_lie_along_the_neck():
    """The search crops are centred on the neck box's middle line, spread along its longer side,
    and map back exactly."""
    box = (100.0, 200.0, 700.0, 300.0)
    vs = neck_search_variants(box, (800, 600))
    assert len(vs) == (len(detector_module.NECK_SEARCH_AT) * len(detector_module.NECK_SEARCH_SIDES)
                       * len(detector_module.NECK_SEARCH_TURNS) * 2)
    centres = np.array([v.back([[111.5, 111.5]])[0] for v in vs])
    sides = sorted({round(224 / float(np.hypot(*v.matrix[0, :2])), 6) for v in vs})
    assert np.allclose(sides, [600 * f for f in detector_module.NECK_SEARCH_SIDES])   # of the image's shorter side
    assert np.allclose(centres[:, 1], 250.0)
    assert np.isclose(centres[:, 0].min(), 100.0) and np.isclose(centres[:, 0].max(), 700.0)
    pts = np.array([[150.0, 210.0], [640.0, 290.0]])
    for v in vs:
        assert np.allclose(v.back(v.forward(pts)), pts)
    # a tall box: along y
    c = np.array([v.back([[111.5, 111.5]])[0] for v in neck_search_variants((10.0, 0.0, 60.0, 400.0), (200, 400))])
    assert np.allclose(c[:, 0], 35.0) and np.isclose(np.ptp(c[:, 1]), 400.0)


def _neck_box_from_csv(root: Path, stem: str) -> tuple:
    pts = np.vstack([read_xy_csv(root / f"{stem}_frets.csv"), read_xy_csv(root / f"{stem}_strings.csv")])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return (*pts.min(0), *pts.max(0))


class _NoPalmDetector:
    """MediaPipe with its palm detector blind: ``detect`` finds nothing, ``detect_crop`` is the
    landmark model alone (what detect_fretting_hand falls back on along the neck)."""

    name = "no palm"

    def __init__(self):
        self.mp = MediaPipeDetector()

    def detect(self, image_bgr):
        return []

    def detect_crop(self, image_bgr):
        return self.mp.detect_crop(image_bgr)


def test_search_along_the_neck_finds_the_hand_without_the_palm_detector(shared_dir):
    """Where no copy shows the palm detector a hand, the landmark model alone on crops along the
    (marked) neck, kept only where tracking converges, finds the fretting hand with its tips on the
    annotated ones (image9, image180); without a neck box nothing is searched; on noise with the
    same box nothing is kept."""
    import cv2

    root = _real(shared_dir) / "guitar-photos"
    det = _NoPalmDetector()
    for stem in ("image9", "image180"):
        img = cv2.imread(str(root / f"{stem}.jpg"))
        box = _neck_box_from_csv(root, stem)
        assert detect_fretting_hand(img, det, tta=0) is None
        d = detect_fretting_hand(img, det, neck_box_px=box, tta=0)
        assert d is not None and "neck search" in d.variant and d.variant.endswith("+ tracked")
        assert d.neck_search
        ag = tip_agreement(d.landmarks.xy_px[list(FINGER_TIPS)], read_xy_csv(root / f"{stem}_fingers.csv"),
                           read_xy_csv(root / f"{stem}_frets.csv"))
        print(stem, d.variant, ag.error_frets)
        assert np.count_nonzero(ag.within) >= len(ag.within) - 1
    noise = np.random.default_rng(0).integers(0, 256, img.shape, dtype=np.uint8)
    assert detect_fretting_hand(noise, det, neck_box_px=box) is None


def test_landmark_model_alone_first_in_a_fresh_process():
    """detect_crop before any full pass in a process finds its model files (MediaPipe's resource
    folder is set by the crop graph itself, not only by the Hands solution)."""
    import subprocess
    import sys

    code = ("import numpy as np; from vpcalib.photos.detector import MediaPipeDetector; "
            "print(MediaPipeDetector().detect_crop(np.zeros((224, 224, 3), np.uint8)))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("[]")


def test_mediapipe_log_chatter_is_dropped_and_other_stderr_kept(shared_dir):
    """A fresh process running both MediaPipe passes on a real hand prints none of MediaPipe's and
    TFLite's start-up lines (~11 a run before; the same process without the filter, as with
    --debug (VPCALIB_DEBUG=1), prints them), while any other line written to file descriptor 2 during a call, an
    error line of a filtered source included, still reaches stderr."""
    import os
    import subprocess
    import sys

    from vpcalib.photos.detector import _is_noise

    photo = shared_dir / "data" / "real" / "guitar-photos" / "image9.jpg"     # found by one full pass
    code = ("import os, cv2; from vpcalib.photos import detector as D; "
            f"img = cv2.imread({str(photo)!r}); d = D.MediaPipeDetector(); "
            "print(len(d.detect(img)), len(d.detect_crop(cv2.resize(img, (224, 224))))); "
            "cm = D._native_stderr_filtered(); cm.__enter__(); "
            "os.write(2, b'a real error line\\nE0000 00:00:1.0 1 landmark_projection_calculator.cc:9] bad ROI\\n'); "
            "cm.__exit__(None, None, None)")
    runs = {}
    for mode, debug in (("filter", "0"), ("raw", "1")):                  # raw: as `vpcalib --debug`
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                           env={**os.environ, "VPCALIB_DEBUG": debug})
        assert r.returncode == 0, r.stderr[-2000:]
        assert r.stdout.split()[0] != "0"                 # the full pass ran and found the hand
        runs[mode] = [ln for ln in r.stderr.splitlines() if _is_noise(ln.encode())]
        assert "a real error line" in r.stderr and "bad ROI" in r.stderr
    assert runs["filter"] == [] and len(runs["raw"]) >= 3, runs


def test_skip_passes_over_the_first_copy_that_shows_a_hand():
    """``skip=1`` (measure's refit of a photo whose first hand failed the fit) keeps the next copy
    that shows a hand, its points mapped back; with no other copy, None."""
    from vpcalib.photos.detector import retry_variants

    img, xy = _blob_image(np.random.default_rng(7))
    det = _BlobsDetector()
    first = detect_fretting_hand(img, det, tta=0)
    nxt = detect_fretting_hand(img, det, tta=0, skip=1)
    names = [v.name for v in retry_variants((900, 600))]
    assert first.variant == "original" and nxt is not None and nxt.variant in names
    assert np.max(np.linalg.norm(nxt.landmarks.xy_px - xy, axis=1)) < 3.0
    assert detect_fretting_hand(img, det, tta=0, skip=1, retries=False) is None
    assert detect_fretting_hand(img, det, tta=0, skip=1000) is None


class _SeenDetector:
    """A stand-in detector that finds nothing and keeps the brightest value of each image it sees."""

    name = "seen"

    def __init__(self):
        self.seen = []

    def detect(self, image_bgr):
        self.seen.append(int(np.asarray(image_bgr).max()))
        return []


def test_an_underexposed_photo_is_brightened_for_the_detector_and_a_normal_one_is_not():
    """The palm detector loses hands in dark photos (the real guitar photos darkened x0.5 lost 7
    hands of 59): a photo darker than any of the real ones reaches the detector brightened, one
    exposed as they are reaches it unchanged (the same array)."""
    from vpcalib.photos.detector import EXPOSURE_MIN_GAIN, exposure_gain, exposure_normalised

    rng = np.random.default_rng(3)
    img = rng.integers(0, 251, (300, 400, 3)).astype(np.uint8)
    assert exposure_gain(img) == 1.0 and exposure_normalised(img) is img
    dark = (img // 2).astype(np.uint8)
    gain = exposure_gain(dark)
    assert EXPOSURE_MIN_GAIN < gain < 2.1
    # the dark photo's brightest 1 % brought up to the real photos' exposure, nothing else changed
    assert np.max(np.abs(exposure_normalised(dark) - np.clip(dark * gain, 0, 255))) <= 1.0
    det = _SeenDetector()
    assert detect_fretting_hand(dark, det, retries=False, tta=0) is None
    assert det.seen and min(det.seen) >= 240
    det = _SeenDetector()
    detect_fretting_hand(img, det, retries=False, tta=0)
    assert det.seen == [int(img.max())]


@pytest.mark.slow
def test_guitar_photos_darkened_keep_their_hand(shared_dir):
    """Real photos whose hand the detector lost when darkened x0.5 (image66, image93: every tip
    within half a fret in the photo as it is): found again, their fingertips where the annotation
    has them."""
    import cv2

    from vpcalib.measure.tip_agreement import tip_agreement

    folder = _real(shared_dir) / "guitar-photos"
    for stem in ("image66", "image93"):
        img = cv2.imread(str(folder / f"{stem}.jpg"))
        dark = np.round(img.astype(np.float32) * 0.5).astype(np.uint8)
        d = detect_fretting_hand(dark)
        assert d is not None, stem
        ta = tip_agreement(d.landmarks.xy_px[[8, 12, 16, 20]], read_xy_csv(folder / f"{stem}_fingers.csv"),
                           read_xy_csv(folder / f"{stem}_frets.csv"))
        assert ta.within.mean() >= 0.75, (stem, ta.error_frets)


class _ReadsByShapeDetector:
    """A stand-in detector: the 21 dots as a hand in every copy, read as a right hand in a landscape
    copy and as a left one in a portrait copy (``portrait=None``: always right)."""

    name = "reads"

    def __init__(self, portrait="left"):
        self.portrait = portrait

    def detect(self, image_bgr):
        h, w = image_bgr.shape[:2]
        yx = np.argwhere(image_bgr[..., 0] == 255)
        if len(yx) != 21:
            return []
        order = np.argsort(image_bgr[yx[:, 0], yx[:, 1], 1])
        hand = self.portrait if (h > w and self.portrait) else "right"
        return [make_detection(yx[order][:, ::-1].astype(float), hand, 0.9, "detector:reads")]


def test_a_hand_read_as_the_other_hand_than_the_neck_implies_is_looked_for_in_the_other_copies():
    """MediaPipe reads a hand's points and its handedness together: on a right-handed guitar's neck
    (the fretting hand a left one) a hand read as a right hand is looked for again in the retry
    copies, and the first copy that reads it as a left hand gives it; where none does, the first
    hand found is kept; without the expectation, the first hand found."""
    img = np.zeros((600, 900, 3), np.uint8)
    rng = np.random.default_rng(4)
    xy = np.stack([rng.choice(900, 21, replace=False), rng.choice(600, 21, replace=False)], 1)
    for k, (x, y) in enumerate(xy):
        img[y, x] = (255, k, 0)
    d = detect_fretting_hand(img, _ReadsByShapeDetector(), tta=0, expected_hand="left")
    assert d.handedness == "left" and d.variant.startswith("rot 90")
    assert np.allclose(d.landmarks.xy_px, xy, atol=1e-9)
    first = detect_fretting_hand(img, _ReadsByShapeDetector(), tta=0)
    assert first.handedness == "right" and first.variant == "original"
    kept = detect_fretting_hand(img, _ReadsByShapeDetector(portrait=None), tta=0, expected_hand="left")
    assert kept.handedness == "right" and kept.variant == "original"
    assert detect_fretting_hand(img, _ReadsByShapeDetector(), tta=0, expected_hand="left",
                                retries=False).variant == "original"
    # measure's refit of a photo whose hand failed the fit (skip=1) gets the next hand in that
    # order, not the same one again (the original's right-read hand was skipped in its place,
    # and the first left-read copy given twice)
    nxt = detect_fretting_hand(img, _ReadsByShapeDetector(), tta=0, expected_hand="left", skip=1)
    assert nxt.handedness == "left" and nxt.variant != d.variant
    # with no left-read copy: the right-read ones in turn
    second = detect_fretting_hand(img, _ReadsByShapeDetector(portrait=None), tta=0, expected_hand="left", skip=1)
    assert second.handedness == "right" and second.variant != "original"
