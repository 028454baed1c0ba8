"""Issue 17, the fit side: real hands, handedness, bad inputs, noise as data.

Real photos: ``../shared/data/real/hand-photos`` (8 hands with 21 annotated
COCO keypoints, no camera: intrinsics fitted). Synthetic hands: the core
model posed in front of a pinhole camera, projected exactly plus 1 px noise.
"""
import json
from pathlib import Path

import numpy as np
import pytest

from vpcalib.core.errors import InputError
from vpcalib.core.hand import forward_kinematics, hand_from_length

W, H = 1280, 960
K = np.array([[1100.0, 0.0, (W - 1) / 2], [0.0, 1100.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
#: Reprojection RMS (% of the landmarks' box diagonal) bound for the real photos
#: that are not failed; the synthetic hands (1 px noise) fit at ~0.3 %.
REAL_MEDIAN_PCT = 5.0
#: ... and per photo (measured: 1.4-9.5 %, median 4.4 %).
REAL_MAX_PCT = 10.0
#: Landmarks down-weighted as outliers per real photo (measured 0-3 of 21).
REAL_MAX_OUTLIERS = 4


def _pct(p: dict) -> float:
    obs = np.array([o for o in p["observed_px"] if o is not None])
    r = np.array([x for x in p["residuals_px"] if x is not None])
    return 100 * float(np.sqrt(np.mean(r ** 2))) / float(np.linalg.norm(obs.max(0) - obs.min(0)))


@pytest.fixture(scope="module")
def synth():
    """Three left hands in the camera frame: true angles, landmarks px (noisy)."""
    from vpcalib.core._jax import jnp

    hand = hand_from_length()
    rng = np.random.default_rng(3)
    out = []
    for k in range(3):
        a = rng.uniform(0.15, 0.6, (5, 4))
        palm = np.array([rng.normal(0, 30), rng.normal(0, 30), 450 + 40 * k,
                         *rng.normal(0, 0.3, 3)])
        lm = np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), hand))
        px = lm[:, :2] / lm[:, 2:] * K[0, 0] + K[:2, 2]
        out.append(dict(a=a, px=px + rng.normal(0, 1.0, px.shape)))
    return hand, out


def test_mirrored_hand_same_angles(synth):
    # A left hand, and its mirror image (a right hand) fitted as a right hand
    # (mirrored back): the same angles, both near the truth.
    from vpcalib.measure.inputs import PhotoInput, mirrored_input
    from vpcalib.measure.photo_fit import fit_many
    from vpcalib.photos.camera_model import CameraModel

    hand, hands = synth
    cam = CameraModel.from_arrays(K)
    left = [PhotoInput(h["px"], np.ones(21)) for h in hands]
    right_img = [PhotoInput(np.column_stack([2 * K[0, 2] - h["px"][:, 0], h["px"][:, 1]]), np.ones(21))
                 for h in hands]
    right = [mirrored_input(p, cam) for p in right_img]
    assert all(p.mirrored for p in right)
    fits = fit_many(left + right, hand, cam)
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    for k, h in enumerate(hands):
        fl, fr = fits[k], fits[k + len(hands)]
        d_lr = np.sqrt(np.mean(((fl.a - fr.a) * span) ** 2))
        d_true = np.sqrt(np.mean(((fl.a - h["a"]) * span) ** 2))
        box = np.linalg.norm(h["px"].max(0) - h["px"].min(0))
        print(f"hand {k}: left vs mirrored {d_lr:.3f} deg, vs truth {d_true:.2f} deg, "
              f"reprojection {100 * fl.reproj_rms_px / box:.2f} % of the box diagonal")
        assert d_lr < 0.5
        assert d_true < 12.0           # one view: depth-ambiguous DOFs (measured 5-10 deg)
        assert fl.reproj_rms_px / box < 0.01          # the synthetic bound: 1 % (measured ~0.3 %)
    # a mirrored input refuses a neck pose (left-handed guitars are not modelled)
    with pytest.raises(ValueError, match="neck"):
        mirrored_input(PhotoInput(hands[0]["px"], np.ones(21), np.eye(3), np.zeros(3)), cam)


def test_sigma_px_is_data_not_a_recompile(synth):
    from vpcalib.measure.inputs import PhotoInput
    from vpcalib.measure.options import FitOptions
    from vpcalib.measure.photo_fit import fit_many, programs_compiled
    from vpcalib.photos.camera_model import CameraModel

    hand, hands = synth
    cam = CameraModel.from_arrays(K)
    inputs = [PhotoInput(h["px"], np.ones(21)) for h in hands]
    f1 = fit_many(inputs, hand, cam, FitOptions(sigma_px=1.0), recheck=False)
    n = programs_compiled()
    f3 = fit_many(inputs, hand, cam, FitOptions(sigma_px=3.0, robust_scale_px=7.5, warmup_scale_px=24.0),
                  recheck=False)
    assert programs_compiled() == n               # no new compiled program
    # the data say the same: as good a reprojection; the noise is 3x, so the
    # covariance of the DOFs the landmarks pin is wider (up to 9x; the prior caps it)
    for a, b in zip(f1, f3):
        assert b.reproj_rms_px < 1.2 * a.reproj_rms_px + 0.1
        assert np.median(np.diag(b.cov) / np.diag(a.cov)) > 2.0


def test_bad_ends_rejected():
    # a start that ended behind the camera, and one whose palm triangle winds the
    # other way round (the mirror solution), are rejected
    from vpcalib.measure.photo_fit import _bad_end

    obs = np.zeros((1, 21, 2))
    obs[0, [0, 5, 17]] = [[0, 0], [100, 0], [0, 100]]
    vis = np.ones((1, 21))
    good_px = obs.copy()
    mirror_px = obs.copy()
    mirror_px[0, [5, 17]] = [[0, 100], [100, 0]]
    cam = np.full((1, 21, 3), 400.0)
    behind = cam.copy()
    behind[0, 3, 2] = -5.0
    got = _bad_end(np.stack([cam, behind, cam]), np.stack([good_px, good_px, mirror_px]),
                   np.stack([obs] * 3), np.stack([vis] * 3))
    assert got.tolist() == [False, True, True]


def test_normalised_coordinates_refused(tmp_path, capsys):
    import cv2

    from vpcalib.cli.main import main
    from vpcalib.measure.inputs import check_pixel_coordinates

    xy = np.random.default_rng(0).uniform(0.2, 0.8, (21, 2))
    with pytest.raises(InputError, match="normalised"):
        check_pixel_coordinates(xy, np.ones(21), (640, 480))
    check_pixel_coordinates(xy * 400, np.ones(21), (640, 480))         # pixels: fine
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((480, 640, 3), np.uint8))
    kp = [v for x, y in xy for v in (float(x), float(y), 2)]
    (tmp_path / "annotations.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "a.png"}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "keypoints": kp}]}))
    rc = main(["measure", str(tmp_path), "--no-detect", "--out", str(tmp_path / "m.json"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "normalised coordinates" in err and "Traceback" not in err
    assert len([ln for ln in err.splitlines() if ln.strip()]) == 1


def _write_photo(folder, name, px, size):
    import cv2

    cv2.imwrite(str(folder / name), np.full((size[1], size[0], 3), 60, np.uint8))
    return {name: (px, np.full(21, 2))}


def test_mixed_sizes_and_unknown_camera(tmp_path, synth):
    # One camera at two resolutions (same aspect): with camera.json, each photo is
    # fitted in the camera scaled to it; without, the focal length is fitted.
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.photos.camera import Camera
    from vpcalib.photos.landmarks import write_coco

    hand, hands = synth
    pts = {}
    pts.update(_write_photo(tmp_path, "big.png", hands[0]["px"], (W, H)))
    half = (hands[1]["px"] + 0.5) * 0.5 - 0.5
    pts.update(_write_photo(tmp_path, "small.png", half, (W // 2, H // 2)))
    write_coco(tmp_path / "annotations.json", pts)
    cam = Camera(K, np.zeros(5), (W, H))
    opts = MeasureOptions(detect=False, hand="left", fit_segments=False)
    doc = measure_folder(tmp_path, cam, opts)
    by = {p["image"]: p for p in doc["photos"]}
    assert {p["status"] for p in by.values()} == {"unlabelled"}, [p.get("message") for p in by.values()]
    assert by["small.png"]["focal_px"][0] == pytest.approx(550.0)
    assert all(p["intrinsics"] == "camera.json" and not p["mirrored"] for p in by.values())
    for name, h in (("big.png", hands[0]), ("small.png", hands[1])):
        span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
        err = np.sqrt(np.mean(((np.asarray(by[name]["a"]) - h["a"]) * span) ** 2))
        print(f"{name}: angle RMS {err:.2f} deg, reprojection {_pct(by[name]):.2f} %")
        assert err < 6.0
    # another aspect ratio is refused for that photo, with the reason
    pts.update(_write_photo(tmp_path, "square.png", hands[2]["px"] * 0.3, (480, 480)))
    write_coco(tmp_path / "annotations.json", pts)
    doc = measure_folder(tmp_path, cam, opts)
    sq = next(p for p in doc["photos"] if p["image"] == "square.png")
    assert sq["status"] == "failed" and "aspect" in sq["message"]


def test_hand_too_small_in_the_photo_is_failed(tmp_path, synth):
    """A hand a few px across: its landmarks cannot pin the angles, so the photo is failed with
    the reason (it used to come out fitted at 0.8 px RMS, every angle's sd 25-60 deg); the same
    hand at the size of the smallest real fretting hand (82 px) is fitted."""
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.quality import MIN_HAND_DIAG_PX
    from vpcalib.photos.camera import Camera
    from vpcalib.photos.landmarks import write_coco

    _, hands = synth
    px = hands[0]["px"]
    centre, diag = px.mean(0), float(np.linalg.norm(np.ptp(px, axis=0)))
    pts = {}
    assert 20.0 < MIN_HAND_DIAG_PX < 82.0
    for name, size in (("tiny.png", 20.0), ("small.png", 82.0)):
        pts.update(_write_photo(tmp_path, name, centre + (px - centre) * size / diag, (W, H)))
    write_coco(tmp_path / "annotations.json", pts)
    doc = measure_folder(tmp_path, Camera(K, np.zeros(5), (W, H)),
                         MeasureOptions(detect=False, hand="left", fit_segments=False))
    by = {p["image"]: p for p in doc["photos"]}
    assert by["tiny.png"]["status"] == "failed" and "spans only 20 px" in by["tiny.png"]["message"]
    assert "\n" not in by["tiny.png"]["message"]
    assert by["small.png"]["status"] == "unlabelled", by["small.png"].get("message")


REAL = ("onehand10k", "panoptic")


@pytest.mark.slow
def test_real_hand_photos(shared_dir):
    # Every real photo is fitted or failed with a reason; none fitted with an
    # absurd fit; the reprojection against the annotations, as % of the hand's
    # box diagonal, has a median within REAL_MEDIAN_PCT.
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    root = shared_dir / "data" / "real" / "hand-photos"
    pct, n_failed = [], 0
    for sub in REAL:
        ann = next((root / sub).glob("test_*.json"))
        doc = measure_folder(root / sub, None, MeasureOptions(annotations=str(ann), detect=False))
        assert len(doc["photos"]) == 4
        for p in doc["photos"]:
            if p["status"] == "failed":
                n_failed += 1
                assert p["message"]
                print(f"{p['image']}: failed: {p['message']}")
                continue
            assert p["intrinsics"] == "fitted"
            assert any("handedness unknown" in w for w in p["warnings"])
            pct.append(_pct(p))
            print(f"{p['image']}: reprojection {pct[-1]:.2f} % of the box diagonal, focal "
                  f"{p['focal_px'][0]:.0f} px, outliers {p['diagnostics']['outliers']}")
            assert pct[-1] <= REAL_MAX_PCT
            # perfect annotations are not dropped en masse (7 of 21 were, at a 2.5 px robust scale)
            assert len(p["diagnostics"]["outliers"]) <= REAL_MAX_OUTLIERS
    print(f"median reprojection {np.median(pct):.2f} % of the box diagonal over {len(pct)} fitted, "
          f"{n_failed} failed")
    assert len(pct) >= 6
    assert np.median(pct) <= REAL_MEDIAN_PCT


def test_hand_proportions_without_a_neck():
    """Issue 17: no neck, 2D landmarks only. A hand 10 % bigger than the start and with its own
    finger proportions: the proportions (per-finger factors) are recovered, the size cannot be
    and is flagged as assumed (the start's length kept), and the angles stay right (a scaled hand
    at a scaled distance projects the same)."""
    from vpcalib.core._jax import jnp
    from vpcalib.measure import PhotoInput, fit_player
    from vpcalib.measure.residuals import scaled_hand
    from vpcalib.photos.camera_model import CameraModel

    hand0 = hand_from_length()
    factors = np.array([1.0, 1.07, 0.94, 1.05, 0.93])           # thumb..little, vs the start
    true = scaled_hand(hand0, jnp.asarray(np.log(np.r_[1.10, factors])))
    rng = np.random.default_rng(8)
    inputs, a_true = [], []
    for k in range(8):
        a = rng.uniform(0.15, 0.6, (5, 4))
        palm = np.array([rng.normal(0, 30), rng.normal(0, 30), 480 + 25 * k, *rng.normal(0, 0.3, 3)])
        lm = np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), true))
        px = lm[:, :2] / lm[:, 2:] * K[0, 0] + K[:2, 2]
        inputs.append(PhotoInput(px + rng.normal(0, 1.0, px.shape), np.ones(21)))
        a_true.append(a)
    pf = fit_player(inputs, hand0, CameraModel.from_arrays(K))
    assert pf.scale_source == "assumed" and pf.n_hand_photos == 8
    assert "assumed, not measured" in pf.message
    assert abs(float(pf.hand_fit.log_scale)) < 1e-3                 # the size: kept, not invented
    got = np.exp(np.asarray(pf.hand_fit.log_finger))
    got_rel = got / got[2]                                          # proportions: relative to the middle
    print("finger factors fitted", np.round(got, 3), "true", factors / 1.0)
    # tolerance: 3 % on each finger's length relative to the middle finger's (the scale is pinned,
    # so the absolute factors absorb the unobservable 10 % together with the palm)
    assert np.all(np.abs(got_rel / (factors / factors[2]) - 1) < 0.03), got_rel
    span = np.degrees(np.asarray(hand0.rom_rad[..., 1] - hand0.rom_rad[..., 0]))

    def rms_deg(fits):
        err = np.stack([(np.asarray(f.a) - a) * span for f, a in zip(fits, a_true)])
        return float(np.sqrt(np.mean(err ** 2)))

    from vpcalib.measure import fit_many
    cam = CameraModel.from_arrays(K)
    rms_fit, rms_start, rms_true = rms_deg(pf.fits), rms_deg(fit_many(inputs, hand0, cam)), rms_deg(
        fit_many(inputs, true, cam))
    print(f"angle RMS {rms_fit:.2f} deg (start hand kept: {rms_start:.2f}, true hand: {rms_true:.2f})")
    assert rms_fit < rms_start


def test_annotation_handedness_carried(tmp_path, synth):
    """Handedness travels in Landmarks2D from any source: a COCO annotation's optional
    "handedness" makes --hand auto mirror a right hand (same angles as the left one); a bad
    value is refused naming the field."""
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.photos.camera import Camera
    from vpcalib.photos.landmarks import read_coco, write_coco

    hand, hands = synth
    pts = {}
    pts.update(_write_photo(tmp_path, "left.png", hands[0]["px"], (W, H)))
    mirrored = np.column_stack([2 * K[0, 2] - hands[0]["px"][:, 0], hands[0]["px"][:, 1]])
    pts.update(_write_photo(tmp_path, "right.png", mirrored, (W, H)))
    write_coco(tmp_path / "annotations.json", pts)
    doc = json.loads((tmp_path / "annotations.json").read_text())
    ids = {im["file_name"]: im["id"] for im in doc["images"]}
    for a in doc["annotations"]:
        a["handedness"] = {ids["left.png"]: "left", ids["right.png"]: "right"}[a["image_id"]]
    (tmp_path / "annotations.json").write_text(json.dumps(doc))
    s = read_coco(tmp_path / "annotations.json")
    assert s.points["right.png"].handedness == "right" and s.points["left.png"].handedness == "left"
    assert s.points["right.png"].clipped_to((W, H)).handedness == "right"
    opts = MeasureOptions(detect=False, fit_segments=False)
    out = {p["image"]: p for p in measure_folder(tmp_path, Camera(K, np.zeros(5), (W, H)), opts)["photos"]}
    assert out["right.png"]["mirrored"] and not out["left.png"]["mirrored"]
    assert out["right.png"]["handedness"] == "right"
    assert not any("handedness unknown" in w for w in out["right.png"]["warnings"])
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    d = np.sqrt(np.mean(((np.array(out["right.png"]["a"]) - np.array(out["left.png"]["a"])) * span) ** 2))
    assert d < 0.5
    doc["annotations"][0]["handedness"] = "Right"
    (tmp_path / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="handedness"):
        read_coco(tmp_path / "annotations.json")


#: Share of the annotated fingertips of the 60 real guitar photos whose FITTED tip lies
#: within half a fret spacing (measured 90.5 % = 172 of 190: even 87/93, odd 85/97, with the
#: detector landmarks' angle prior sigma 0.6; the floor is the issue's goal, 171, one tip below:
#: a tip at 0.5 fret (image15's ring) can flip with the machine's arithmetic; 171 = 90.0 % with
#: sigma 1.0 since the refit of a photo whose hand failed the fit takes the next hand in the
#: detector's order of preference instead of the same one again (image87); 169 with the
#: detector's test-time augmentation, its search along the neck where the palm detector finds
#: no hand, the fit's restarts, the next copy's hand where the first failed the fit, and a hand
#: read as a right hand on the neck looked for again as a left one; 166 before that, 161
#: before that refit, 159 before the search; 74 % before TTA; a photo without a hand counts
#: its tips as misses). Nearly all misses left are the detector's (docs/measure.md,
#: scripts/diagnose_tips.py).
FITTED_TIPS_REACHED = 0.90


def _share(within, parity, odd) -> str:
    w = [v for v, p in zip(within, parity) if p == odd]
    return f"{int(np.sum(w))}/{len(w)}"


@pytest.mark.slow
def test_guitar_photos_fitted_tips(shared_dir):
    """End to end as a user runs it (`vpcalib measure DIR --landmarks detector`: each photo's
    landmark noise 1.3 % of its hand's size; neck
    from the marked frets and strings, focal length fitted): the fit's reprojected fingertips
    against imageN_fingers.csv, in units of the local fret spacing (imageN_frets.csv)."""
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.tip_agreement import tip_agreement
    from vpcalib.photos.neck_csv import read_xy_csv

    folder = shared_dir / "data" / "real" / "guitar-photos"
    doc = measure_folder(folder, None, MeasureOptions(landmarks="detector"))
    by = {p["image"]: p for p in doc["photos"]}
    paths = sorted(folder.glob("image*.jpg"))
    assert len(paths) == 60 and set(by) == {p.name for p in paths}
    within, parity, n_fitted = [], [], 0
    # fitted photos warned of a poor fit, and not: their tips' half-fret verdicts and distances
    # from the annotated tips in % of the hand's size
    by_warning = {True: ([], []), False: ([], [])}
    for p in paths:
        ph = by[p.name]
        assert ph["status"] in ("ok", "failed") and (ph["status"] == "ok" or ph["message"])
        xy = None
        if ph["status"] == "ok":
            n_fitted += 1
            xy = np.array(ph["landmarks_px"])[[8, 12, 16, 20]]
        annotated = read_xy_csv(p.with_name(p.stem + "_fingers.csv"))
        w = list(tip_agreement(xy, annotated, read_xy_csv(p.with_name(p.stem + "_frets.csv"))).within)
        within += w
        parity += [int(p.stem[len("image"):]) % 2] * len(w)
        if ph["status"] == "ok":
            seen = np.array([o if o is not None else (np.nan, np.nan) for o in ph["observed_px"]])
            size = np.linalg.norm(np.nanmax(seen, 0) - np.nanmin(seen, 0))
            shown = annotated[:, 0] >= 0
            poor = any(x.startswith("poor fit:") for x in ph["warnings"])
            # a poor fit's tips off the label's places point at the fit, not the label
            assert not (poor and any("is the chord label right" in x for x in ph["warnings"])), ph["warnings"]
            verdicts, dist = by_warning[poor]
            verdicts += w
            dist += list(100 * np.linalg.norm(xy[shown] - annotated[shown], axis=1) / size)
    share = float(np.mean(within))
    # the poor-fit warning (its threshold from the annotated hand photos, not these) marks photos
    # whose fitted tips lie further from the annotated ones (measured: median 16.7 % of the hand's
    # size against 4.9 %; within half a fret 76 % against 90 %)
    (v1, d1), (v0, d0) = by_warning[True], by_warning[False]
    print(f"poor-fit warning on photos with {len(d1)} tips: median {np.median(d1):.1f} % of the hand's size "
          f"from the annotated, {np.mean(v1):.0%} within half a fret; the other fitted photos' "
          f"{np.median(d0):.1f} %, {np.mean(v0):.0%}")
    assert d1 and np.median(d1) > 1.5 * np.median(d0)
    # the fingertips' string and fret (in the neck frame) against the chord label's: needs the neck
    # pose registered in the camera the photo was fitted in (measured 59 of 141; 41 when the neck
    # kept the pose found with the first candidate focal length)
    tips = [t for ph in doc["photos"] for t in ph.get("fingertips", []) if t["expected_string"] is not None]
    match = sum((t["nearest_string"], t["nearest_fret"]) == (t["expected_string"], t["expected_fret"])
                for t in tips)
    n_neck = sum(bool(ph.get("neck_known")) for ph in doc["photos"])
    print(f"{n_fitted}/60 fitted, {n_neck} with their neck; fitted tips within half a fret spacing: "
          f"{int(np.sum(within))} of {len(within)} = {100 * share:.1f} % of the annotated tips (goal 90 %); "
          f"even-numbered photos {_share(within, parity, 0)}, odd {_share(within, parity, 1)}; "
          f"string and fret as labelled: "
          f"{match} of {len(tips)}")
    assert match >= 50
    # a hand whose depth against the neck the photo does not pin (the chord's fingertips beyond a
    # lifted finger's reach off the strings) says so once, and does not blame the chord label
    from vpcalib.measure.folder import MAX_LIFT_MM

    for ph in doc["photos"]:
        if not ph.get("neck_known"):
            continue
        pressed = [abs(t["height_mm"]) for t in ph.get("fingertips", []) if t["expected_string"] is not None]
        depth = [w for w in ph.get("warnings", []) if "does not pin the hand's depth" in w]
        if pressed and np.median(pressed) > MAX_LIFT_MM:
            assert len(depth) == 1 and not any("is the chord label right" in w for w in ph["warnings"]), ph["image"]
    assert len(within) == 190
    assert n_fitted >= 0.85 * 60
    assert share >= FITTED_TIPS_REACHED
    _plane_photos_read(doc, PLANE_PHOTOS_WITH_MARKS)


#: Photos whose neck is registered in the image but fits no pose in their candidate cameras
#: (``neck_plane``): with their marks 6 (their marks fit a pose only at 70-200 mm-equivalent:
#: crops of larger photos), 17 of their 18 labelled tips on the label's fret; with nothing
#: marked 4, 10 of 12.
PLANE_PHOTOS_WITH_MARKS = 5
PLANE_PHOTOS_WITHOUT_MARKS = 3


def _plane_photos_read(doc: dict, n_min: int) -> None:
    """The photos with a neck plane and no pose: each fingertip's nearest string and fret, none
    said to press (not measured without a pose), and the frets mostly the label's."""
    planes = [ph for ph in doc["photos"] if ph.get("neck_plane")]
    assert len(planes) >= n_min
    for ph in planes:
        assert not ph["neck_known"] and len(ph["fingertips"]) == 5
        assert all(t["pressing"] is None and t["height_mm"] is None and t["nearest_fret"] is not None
                   for t in ph["fingertips"]), ph["image"]
        assert any("neck registered in the image, but in no candidate camera as a pose" in w for w in ph["warnings"])
    tips = [t for ph in planes for t in ph["fingertips"] if t["expected_string"] is not None]
    frets = sum(t["nearest_fret"] == t["expected_fret"] for t in tips)
    print(f"neck plane without a pose: {len(planes)} photos, {frets} of {len(tips)} labelled tips on the label's fret")
    assert frets >= 0.75 * len(tips)


#: Fitted tips within half a fret on the 60 photos turned a quarter turn clockwise, saved
#: losslessly (the photos as they are: 171/190). Measured 169/190 (scripts/measure_transforms.py's
#: JPEG copies: 167); 153 before the detector ran on the photo turned back to its neck's
#: direction (JPEG copies: 145).
TURNED_TIPS_REACHED = 0.86


@pytest.mark.slow
def test_guitar_photos_turned_a_quarter_turn_fit_as_they_are(tmp_path, shared_dir):
    """A photo held the other way (portrait, no EXIF tag to say so): the 60 real guitar photos
    turned 90 degrees clockwise, their marks turned with them, fitted end to end; the neck tells
    the detector which way the photo is turned (``detect_fretting_hand(neck_heading_px=)``)."""
    import sys

    import cv2

    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.tip_agreement import tip_agreement
    from vpcalib.photos.neck_csv import read_xy_csv

    # the benchmarks' own turn (cv2.rotate and its point map), not the detector's
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from photo_transforms import TRANSFORMS, transform_xy

    rot = TRANSFORMS["rot90cw"]
    src = shared_dir / "data" / "real" / "guitar-photos"
    labels = json.loads((src / "labels.json").read_text())
    turned = {}
    for p in sorted(src.glob("image*.jpg")):
        img = cv2.imread(str(p))
        cv2.imwrite(str(tmp_path / f"{p.stem}.png"), rot.image(img))
        turned[f"{p.stem}.png"] = labels[p.name]
        for kind in ("fingers", "frets", "strings"):
            xy = transform_xy(rot, read_xy_csv(p.with_name(f"{p.stem}_{kind}.csv")), img.shape[1::-1])
            np.savetxt(tmp_path / f"{p.stem}_{kind}.csv", np.where(np.isfinite(xy), xy, -1.0), delimiter=",",
                       fmt="%.3f")            # -1,-1: not visible
    (tmp_path / "labels.json").write_text(json.dumps(turned))
    doc = measure_folder(tmp_path, None, MeasureOptions(landmarks="detector"))
    within, n_turned = [], 0
    for ph in doc["photos"]:
        stem = Path(ph["image"]).stem
        xy = np.array(ph["landmarks_px"])[[8, 12, 16, 20]] if ph["status"] == "ok" else None
        within += list(tip_agreement(xy, read_xy_csv(tmp_path / f"{stem}_fingers.csv"),
                                     read_xy_csv(tmp_path / f"{stem}_frets.csv")).within)
        n_turned += ph.get("diagnostics", {}).get("detector", {}).get("variant", "").startswith("turn 90")
    print(f"turned photos: fitted tips within half a fret {int(np.sum(within))} of {len(within)}; "
          f"{n_turned} detected turned back")
    assert len(within) == 190 and n_turned >= 45
    assert np.mean(within) >= TURNED_TIPS_REACHED


#: Without marks (the neck from line detection, the camera unknown): photos with a neck pose, and
#: the pressed fingertips on the chord label's (string, fret). Measured 24 and 38 (of 74 on those
#: photos); 8 and 7 (of 22) with the pose fitted to the coarse wire ends (checked: the test fails),
#: 7 and 6 (of 19) before line detection turned the photo too.
NO_MARKS_NECKS = 22
NO_MARKS_ON_LABEL = 34


@pytest.mark.slow
def test_guitar_photos_without_marks_get_their_necks_from_the_photo(tmp_path, shared_dir):
    """As a phone user runs it: the 60 real guitar photos and their chord labels, nothing marked
    (`vpcalib measure DIR --landmarks detector`). The neck comes from line detection and its pose
    in each photo's candidate cameras; on those photos the fingertips' (string, fret) are read.
    The fitted tips are scored against the annotation kept out of the folder."""
    import shutil

    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.tip_agreement import tip_agreement
    from vpcalib.photos.neck_csv import read_xy_csv

    src = shared_dir / "data" / "real" / "guitar-photos"
    for p in sorted(src.glob("image*.jpg")):
        shutil.copy(p, tmp_path)
    shutil.copy(src / "labels.json", tmp_path)
    doc = measure_folder(tmp_path, None, MeasureOptions(landmarks="detector"))
    assert len(doc["photos"]) == 60
    necks = [ph for ph in doc["photos"] if ph.get("neck_known")]
    assert {ph["diagnostics"]["neck"]["method"] for ph in necks} == {"lines"}
    tips = [t for ph in necks for t in ph.get("fingertips", []) if t["expected_string"] is not None]
    on_label = sum((t["nearest_string"], t["nearest_fret"]) == (t["expected_string"], t["expected_fret"])
                   for t in tips)
    within = []
    for ph in doc["photos"]:
        stem = Path(ph["image"]).stem
        xy = np.array(ph["landmarks_px"])[[8, 12, 16, 20]] if ph["status"] == "ok" else None
        within += list(tip_agreement(xy, read_xy_csv(src / f"{stem}_fingers.csv"),
                                     read_xy_csv(src / f"{stem}_frets.csv")).within)
    print(f"no marks: {len(necks)} of 60 photos with a neck; {on_label} of {len(tips)} pressed fingertips on "
          f"the label's string and fret; fitted tips within half a fret {int(np.sum(within))} of {len(within)}")
    assert len(necks) >= NO_MARKS_NECKS
    assert on_label >= NO_MARKS_ON_LABEL
    assert len(within) == 190 and np.mean(within) >= 0.80
    _plane_photos_read(doc, PLANE_PHOTOS_WITHOUT_MARKS)


@pytest.mark.slow
def test_a_hand_size_no_hand_has_is_not_reported_as_measured(tmp_path, shared_dir):
    """Real photo image120 alone, no marks (its neck from line detection, camera unknown): its
    contacts on the neck give a hand 0.27 times the starting one (49 mm), which the folder used to
    report as measured. A size outside HAND_SCALE_RANGE is refused with the reason, and the
    starting hand is used (said so)."""
    import shutil

    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.player import HAND_SCALE_RANGE, SCALE_NOT_PINNED

    src = shared_dir / "data" / "real" / "guitar-photos"
    shutil.copy(src / "image120.jpg", tmp_path)
    labels = json.loads((src / "labels.json").read_text())
    (tmp_path / "labels.json").write_text(json.dumps({"image120.jpg": labels["image120.jpg"]}))
    doc = measure_folder(tmp_path, None, MeasureOptions(landmarks="detector", sigma_px=4.0))
    hf = doc["hand_fit"]
    assert doc["photos"][0]["neck_known"]                       # the neck is there: the contacts count
    assert not (hf["fitted"] and hf["scale_source"] == "neck"
                and not HAND_SCALE_RANGE[0] <= hf["scale"] <= HAND_SCALE_RANGE[1]), hf
    assert "not pinned" in hf["message"] and "times the starting one" in hf["message"]
    assert hf["reason"] == SCALE_NOT_PINNED
    assert doc["photos"][0]["status"] != "failed", doc["photos"][0].get("message")


@pytest.mark.slow
def test_a_detector_hand_the_detector_does_not_confirm_is_not_reported_ok_without_a_word(shared_dir):
    """Real photos whose detector hand fits plausibly with its fingertips far from the annotated
    ones (median 33-77 % of the hand's size), which measure used to report ok with no word on the
    fit: image3 and image120 (the palm detector saw no hand: found along the neck; image3's by one
    of three TTA passes again). Each now says its hand is uncertain, and its fingertips off the
    chord label's places do not blame the label. image105 (3 of 3 tips right, two passes agree)
    gets no such warning."""
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.quality import UNCERTAIN_HAND

    folder = shared_dir / "data" / "real" / "guitar-photos"
    names = {"image3.jpg", "image120.jpg", "image105.jpg"}
    doc = measure_folder(folder, None, MeasureOptions(landmarks="detector"), only=names)
    by = {p["image"]: p for p in doc["photos"]}
    assert set(by) == names
    for name in names - {"image105.jpg"}:
        ph = by[name]
        assert ph["status"] == "ok", (name, ph.get("message"))
        assert sum(w.startswith(UNCERTAIN_HAND) for w in ph["warnings"]) == 1, (name, ph["warnings"])
        assert not any("is the chord label right" in w for w in ph["warnings"]), (name, ph["warnings"])
    assert not any(w.startswith(UNCERTAIN_HAND) for w in by["image105.jpg"]["warnings"])
