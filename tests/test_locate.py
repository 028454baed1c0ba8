"""vpcalib locate: fingertips -> (string, fret) through the pad model, on the real
annotated photos (../shared/data/real/guitar-photos) and on toy geometry."""
import json

import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.chords import ChordPosition
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.chord_decode import decode_positions, position_table
from vpcalib.measure.locate import (
    PAD_BACK_MM,
    cell_confidence,
    locate_tips,
    pad_point_mm,
    position_tips,
    press_points_mm,
)
from vpcalib.photos.neck_pose import Registration


@pytest.fixture(scope="module")
def real(shared_dir):
    d = shared_dir / "data" / "real" / "guitar-photos"
    return d, shared_dir / "data" / "chords-db" / "guitar.json"


def _identity_reg(mm_per_px=0.1):
    """Image px -> plane mm: x = u * s, y = v * s - 17.5 (string 6 at v = 0)."""
    H = np.array([[mm_per_px, 0, 0], [0, mm_per_px, -17.5], [0, 0, 1.0]])
    return Registration(H, None, None, 0.5, 6, {"plane_z_mm": 0.0, "model": "homography"})


def test_pad_lies_back_along_the_finger():
    np.testing.assert_allclose(pad_point_mm([0, 0, 0], [0, 20, 0], 3.0), [0, 3, 0])
    reg = _identity_reg()
    tips = np.array([[100.0, 10.0], [np.nan, np.nan]])
    p = press_points_mm(tips, reg)                               # default: towards the 1st string (+y)
    np.testing.assert_allclose(p[0], [10.0, 1.0 - 17.5 + PAD_BACK_MM])
    assert np.all(np.isnan(p[1]))
    p = press_points_mm(tips, reg, dips_px=np.array([[300.0, 10.0], [0, 0]]))  # DIP along +x
    np.testing.assert_allclose(p[0], [10.0 + PAD_BACK_MM, 1.0 - 17.5])


def test_cell_confidence_peaks_in_the_middle():
    neck = NeckGeometry()
    x, y, _ = neck.target(2, 3)
    sf, p_mid = cell_confidence(x, y, 1.0, neck)
    assert (sf.string_index, sf.fret) == (2, 3) and p_mid > 0.9
    spacing = (neck.string_y(3, x) - neck.string_y(2, x))
    sf2, p_edge = cell_confidence(x, y + 0.49 * spacing, 1.0, neck)
    assert sf2.string_index == 2 and p_edge < 0.6
    # a tip one spacing across lands on the next string
    loc = locate_tips(np.array([[x * 10, (y + 17.5 - PAD_BACK_MM) * 10]]), _identity_reg(), neck,
                      fingers=("index",))
    assert (loc[0].string_number, loc[0].fret) == (6 - 2, 3)


def test_decode_prefers_a_library_shape_and_frees_a_raised_finger():
    """Two fingers near a cell border: the joint decode puts them where a library
    position has them; a third finger no position uses is declared free."""
    neck = NeckGeometry()
    pos = [ChordPosition("X", 0, (-1, 3, 2, 0, 0, 0), (0, 2, 1, 0, 0, 0)),
           ChordPosition("Y", 0, (-1, -1, 0, 2, 3, 2), (0, 0, 0, 1, 3, 2))]
    table = position_table(pos, position_tips)
    x2, y2, _ = neck.target(2, 2)                           # index on string 4, fret 2
    x1, y1, _ = neck.target(1, 3)                           # middle on string 5, fret 3
    sp = neck.string_y(1, x1) - neck.string_y(0, x1)
    press = np.array([[x2, y2 + 0.45 * sp], [x1, y1 - 0.45 * sp], [np.nan, np.nan], [x1, -60.0]])
    d = decode_positions(press, np.full(4, 2.0), neck, table)
    assert d["best"] == 0 and d["cells"][:2] == [(4, 2), (5, 3)] and d["pressing"].tolist() == [1, 1, 0, 0]
    assert 0.5 < d["share"] <= 1.0
    # a shape no position has (both fingers on one string, far apart): refused, not forced
    press = np.array([[x1, y1], [float(neck.target(1, 9)[0]), y1], [np.nan, np.nan], [np.nan, np.nan]])
    assert decode_positions(press, np.full(4, 1.0), neck, table)["best"] is None


def test_locate_real_photos_chord_agreement(real, tmp_path, capsys):
    """Annotated tips through the pad model, the pressed set decoded jointly over the
    WHOLE chords-db library (chord_decode): the set equals one of the labelled chord's
    positions. Goal 70 %: measured 42 of 59 = 71 % (even photos, where the free-finger
    cost and the pad sd were chosen, 24/29; odd photos 18/30 = 60 %); per-finger
    snap alone 61 %."""
    d, chords = real
    rc = main(["locate", str(d), "--chords", str(chords), "--out", str(tmp_path / "loc.json"), "--quiet"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    doc = json.loads((tmp_path / "loc.json").read_text())
    s = doc["summary"]
    assert s["n_photos"] == 60 and s["n_located"] >= 55 and s["n_labelled"] == s["n_located"]
    failed = [p for p in doc["photos"] if p["status"] != "ok"]
    assert rc == (3 if failed else 0)                               # partial where a photo is skipped
    assert len([ln for ln in cap.err.splitlines() if ln.strip()]) == len(failed)
    rate = s["n_chord_match"] / s["n_labelled"]
    odd = [p for p in doc["photos"] if p["status"] == "ok" and int(p["image"][5:-4]) % 2]
    n_odd = sum(p.get("chord_match") is not None for p in odd)
    print(f"chord-set agreement {s['n_chord_match']}/{s['n_labelled']} = {rate:.0%}; odd photos "
          f"{n_odd}/{len(odd)}")
    assert rate >= 0.70
    assert n_odd / len(odd) >= 0.55                                 # the held-out half (measured 60 %)
    assert all(p["decode"]["id"] is not None for p in doc["photos"] if p.get("chord_match"))
    models = [p["registration"]["model"] for p in doc["photos"] if p["status"] == "ok"]
    assert sum(m.endswith("+strings") for m in models) >= 30       # the string refit mostly applies
    # the confidence means something: tips of matching photos are more confident
    conf = {True: [], False: []}
    for p in doc["photos"]:
        if p["status"] == "ok":
            conf[p.get("chord_match") is not None] += [t["confidence"] for t in p["fingertips"] if t["visible"]]
    assert np.mean(conf[True]) > np.mean(conf[False])


def test_locate_reads_neck_json_back(real, tmp_path, capsys):
    """camera --points writes neck.json; locate --neck reads it: the same answer as
    registering the CSV marks directly."""
    d, _ = real
    rcs = [main(["camera", "--points", str(d), "--out", str(tmp_path / "neck.json"), "--quiet"]),
           main(["locate", str(d), "--neck", str(tmp_path / "neck.json"), "--out", str(tmp_path / "a.json"),
                 "--quiet"]),
           main(["locate", str(d), "--out", str(tmp_path / "b.json"), "--quiet"])]
    capsys.readouterr()
    a = json.loads((tmp_path / "a.json").read_text())["photos"]
    b = json.loads((tmp_path / "b.json").read_text())["photos"]
    partial = 3 if any(p["status"] != "ok" for p in a) else 0       # image144 is refused (one mark line)
    assert rcs == [partial] * 3
    assert [p["status"] for p in a] == [p["status"] for p in b]
    for pa, pb in zip(a, b):
        for ta, tb in zip(pa.get("fingertips", []), pb.get("fingertips", [])):
            assert (ta.get("string"), ta.get("fret")) == (tb.get("string"), tb.get("fret"))


def test_locate_without_registration_is_one_line(tmp_path, capsys):
    (tmp_path / "p").mkdir()
    rc = main(["locate", str(tmp_path / "p"), "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no neck registration" in err[0]


def test_plane_pose_recovers_the_camera_pose_from_a_homography():
    """The fitted-hand path poses the registered plane from its homography (IPPE): on a
    synthetic camera the known neck -> camera pose comes back, and a point's image maps
    back to its plane position through the registration."""
    import cv2

    from vpcalib.measure.fitted_press import neck_box_px, plane_pose
    from vpcalib.photos.camera import Camera

    neck = NeckGeometry()
    cam = Camera(np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]), np.zeros(5), (1280, 720), {})
    R = cv2.Rodrigues(np.array([2.6, 0.3, -0.2]))[0]
    t = np.array([-40.0, 10.0, 400.0])
    assert (-R.T @ t)[2] > 0                                     # the camera sees the string side
    mm = np.array([[x, y] for x in (0.0, 40.0, 90.0, 140.0) for y in (-20.0, 0.0, 20.0)])
    uv = (mm @ R[:, :2].T + t) @ cam.K.T
    uv = uv[:, :2] / uv[:, 2:]
    H = cv2.findHomography(uv, mm)[0]
    reg = Registration(H, None, None, 0.1, len(mm), {"plane_z_mm": 0.0, "model": "homography"})
    R2, t2 = plane_pose(reg, neck, cam)
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(t2, t, atol=1e-3)
    x0, y0, x1, y1 = neck_box_px(reg, neck)
    assert x0 < uv[:, 0].min() and x1 > uv[:, 0].max() and y0 < uv[:, 1].min() and y1 > uv[:, 1].max()
    # a camera under the board (the plane seen from behind) gives no pose
    flip = np.diag([1.0, -1.0, -1.0])
    uvb = (np.column_stack([mm, np.zeros(len(mm))]) @ (R @ flip).T + t) @ cam.K.T
    Hb = cv2.findHomography(uvb[:, :2] / uvb[:, 2:], mm)[0]
    assert plane_pose(Registration(Hb, None, None, 0.1, len(mm), {}), neck, cam) is None


def test_contact_term_pins_the_depth_and_the_hand_size(neck, paper_params, builtin_library):
    """Synthetic photo of an energy-minimum C chord (true hand 178 mm; index, middle, ring press),
    fitted with the contact term given all four seen fingertips (the fit is not told which press).

    * Depth along the lines of sight (only the palm and the tips seen): a 200 mm hand fits the
      points exactly with its pads ~40 mm through the string plane; with the contact term the
      pressing pads come onto the plane. The free little finger, seen whole, stays where its
      points put it (below the plane).
    * Hand size (all 21 points): without contact, 178 and 200 mm hands fit at the SAME cost (the
      monocular scale ambiguity); with it, the true size costs least among 165 / 178 / 200 mm.
    """
    import cv2

    from vpcalib.core._jax import jax
    from vpcalib.core.chords import analyse, select, stack_targets
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.solve import minimize_batch
    from vpcalib.measure import FitOptions, PhotoInput, fit_many
    from vpcalib.measure.contact import DIP_IDX, TIP_IDX, PadContact
    from vpcalib.photos.camera_model import CameraModel

    tg = stack_targets([analyse(p, neck).targets for p in select(builtin_library, ("C",))])
    lm = np.asarray(jax.tree_util.tree_map(np.asarray, minimize_batch(paper_params, tg, hand_from_length(178.0)))
                    .landmarks_mm[0])
    pressing = np.asarray(tg.press[0])[1:] > 0                        # C: index, middle, ring
    z0 = neck.string_height_mm

    def pad_h(pts):
        pts = np.asarray(pts)
        return pad_point_mm(pts[list(TIP_IDX)], pts[list(DIP_IDX)])[:, 2] - z0

    K = np.array([[1150.0, 0, 640], [0, 1150.0, 480], [0, 0, 1]])
    c = lm.mean(0) + np.array([0.0, 120.0, 400.0])                    # camera above the board
    zc = (lm.mean(0) - c) / np.linalg.norm(lm.mean(0) - c)
    xc = np.cross([1.0, 0, 0], zc)
    xc /= np.linalg.norm(xc)
    R = np.stack([xc, np.cross(zc, xc), zc])
    t = -R @ c
    px = cv2.projectPoints(lm, cv2.Rodrigues(R)[0], t, K, np.zeros(5))[0].reshape(21, 2)
    press = np.array([0.0, 1, 1, 1, 1])                               # every seen fingertip
    full = PhotoInput(px, np.ones(21), R, t, press, z0)
    w = np.zeros(21)
    w[[0, 1, 5, 9, 13, 17, *TIP_IDX, 4]] = 1.0                        # palm and tips only
    sparse = PhotoInput(px, w, R, t, press, z0)
    cam = CameraModel.from_arrays(K, np.zeros(5))

    def fit(inputs, length, con):
        return fit_many(inputs, hand_from_length(length), cam, FitOptions(), recheck=False, contact_pads=con)

    con = PadContact()
    off_full, off_sparse = fit([full, sparse], 200.0, None)
    on_full, on_sparse = fit([full, sparse], 200.0, con)
    true_h = pad_h(lm)
    assert np.all(np.abs(pad_h(off_sparse.landmarks_mm)[pressing]) > 20.0)  # depth not pinned
    h = pad_h(on_sparse.landmarks_mm)
    np.testing.assert_allclose(h[pressing], true_h[pressing], atol=3.0)
    # (the free little finger's depth is not pinned by its tip alone: the angle prior places it,
    # and the contact term may then take it; even the true 178 mm hand's lands 12.7 mm off at
    # prior_sigma 1.0. Seen whole, below.) Nor does the 200 mm hand's reprojection with its pads on
    # the plane (0.6 px at prior_sigma 1.0, 1.3 at 0.6: the palm takes it); at the true size the
    # contact and the points agree:
    assert float(fit([sparse], 178.0, con)[0].reproj_rms_px) < 0.1
    # the hand's size: the same cost without contact, the true size wins with it
    off_true = fit([full], 178.0, None)[0]
    assert abs(float(off_true.cost) - float(off_full.cost)) < 0.01 * float(off_true.cost)
    on = {178.0: fit([full], 178.0, con)[0], 165.0: fit([full], 165.0, con)[0], 200.0: on_full}
    assert min(on, key=lambda k: float(on[k].cost)) == 178.0
    assert float(on[200.0].cost) > 2 * float(on[178.0].cost) and float(on[165.0].cost) > 2 * float(on[178.0].cost)
    np.testing.assert_allclose(pad_h(on[178.0].landmarks_mm)[pressing], true_h[pressing], atol=1.5)
    # the free little finger, seen whole, is not drawn onto the plane: it stays below (12.7 mm)
    assert abs(pad_h(on[178.0].landmarks_mm)[~pressing][0] - true_h[~pressing][0]) < 3.0


def test_fitted_press_points_replace_the_pad_model_where_given():
    neck = NeckGeometry()
    x, y, _ = neck.target(2, 3)
    tips = np.array([[x * 10, (y + 17.5) * 10], [x * 10, (y + 17.5) * 10]])
    fitted = np.array([[x, y + 7.0], [np.nan, np.nan]])             # second finger: no fit
    loc = locate_tips(tips, _identity_reg(), neck, fingers=("index", "middle"), fitted_mm=fitted)
    assert [t.press for t in loc] == ["fitted_hand", "pad_model"]
    assert loc[0].y_mm == pytest.approx(y + 7.0) and loc[1].y_mm == pytest.approx(y + PAD_BACK_MM)
    assert loc[0].string_number == 6 - 3                           # a spacing across: the next string


def _agreement(doc):
    """(matches, located) over all, even- and odd-numbered photos."""
    ok = [p for p in doc["photos"] if p["status"] == "ok"]
    out = {}
    for half, keep in (("all", lambda n: True), ("even", lambda n: n % 2 == 0), ("odd", lambda n: n % 2 == 1)):
        ps = [p for p in ok if keep(int(p["image"][5:-4]))]
        out[half] = (sum(p.get("chord_match") is not None for p in ps), len(ps))
    return out


@pytest.fixture(scope="module")
def fitted_hands(real):
    """The hand fits of the 60 real photos, once (MediaPipe landmarks + annotated tips, the
    measure stage's batched fit: one compiled program)."""
    from vpcalib.measure.locate import locate_folder

    d, chords = real
    cache = {}
    doc = locate_folder(d, chords=chords, press="fitted", fitted=cache)
    return doc, cache


# the end-to-end tier: it fits the hand on all 60 real photos (about a minute on 2 cores)
@pytest.mark.slow
def test_locate_press_from_the_fitted_hand(real, fitted_hands, tmp_path):
    """--press fitted: each press point from the hand fitted to the photo (the pad of the
    fitted distal segment), the pad model where no hand is fitted or the fit is refused.
    With the contact term (seen pads pulled onto the string plane, sd 2 mm) and three
    candidate hand sizes, measured: 44/60 photos fitted (3 no hand found, 11 implausible fits,
    1 no plane pose), of which 25 are refused because their pads still lie > 10 mm off the
    plane: 19 photos use the fitted hand (12 before the contact term, at a 20 mm gate).
    Chord-set agreement with the decode 42/59 = 71 % (even 24/29, odd 18/30 = 60 %), per-finger
    snap 36/59 (even 21/29, odd 15/30): the pad model's decode (42/59, odd 18/30) and snap
    (36/59) but a worse held-out snap (pad 16/30), so the fitted path stays opt-in
    (docs/neck.md)."""
    from vpcalib.core.io import write_json
    from vpcalib.measure.fitted_press import MAX_PAD_HEIGHT_MM
    from vpcalib.measure.locate import locate_folder

    d, chords = real
    doc, cache = fitted_hands
    write_json(tmp_path / "loc.json", doc, "locate")                  # valid against the schema
    ok = [p for p in doc["photos"] if p["status"] == "ok"]
    fitted = [p for p in ok if p["hand_fit"]["status"] == "ok"]
    assert len(fitted) >= 17                            # measured 19; 12 without the contact term
    for p in fitted:                                                   # used: its pads on the plane
        assert abs(np.median(p["hand_fit"]["pad_height_mm"])) <= MAX_PAD_HEIGHT_MM
    refused = [p for p in ok if "off the string plane" in p["hand_fit"].get("message", "")]
    assert len(refused) >= 1                                           # refused with the height, not used
    for p in refused:
        h = float(p["hand_fit"]["message"].split(" lie ")[1].split(" mm")[0])
        assert abs(h) > MAX_PAD_HEIGHT_MM
    for p in ok:
        kinds = {t["press"] for t in p["fingertips"] if t["visible"]}
        assert kinds <= ({"fitted_hand"} if p["hand_fit"]["status"] == "ok" else {"pad_model"})
        if p["hand_fit"]["status"] != "ok":
            assert p["hand_fit"]["message"]                                # says why it fell back
    on = _agreement(doc)
    off = _agreement(locate_folder(d, chords=chords, press="fitted", decode=False, fitted=cache))
    pad = _agreement(locate_folder(d, chords=chords))
    print("fitted decode", on, "fitted snap", off, "pad decode", pad)
    assert on["all"][0] / on["all"][1] >= 0.69 and on["odd"][0] / on["odd"][1] >= 0.56
    assert off["all"][0] / off["all"][1] >= 0.59                          # 36/59 (34/59 without contact)
    assert on["all"][0] > off["all"][0]                                   # the decode helps here too
    assert pad["all"][0] / pad["all"][1] >= 0.70                          # the default is unchanged


def test_locate_cli_press_fitted(real, tmp_path, capsys):
    """The CLI's --press fitted on a copy of three real photos: each line says whether the
    hand was fitted (or why the pad model was used); each tip says which press point."""
    import shutil

    d, _ = real
    sub = tmp_path / "p"
    sub.mkdir()
    for stem in ("image69", "image102", "image42"):              # two fitted, one refused (measured)
        for f in d.glob(f"{stem}*"):
            shutil.copy(f, sub / f.name)
    assert main(["locate", str(sub), "--press", "fitted", "--out", str(tmp_path / "l.json")]) == 0
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "l.json").read_text())
    assert doc["press"] == "fitted" and len(doc["photos"]) == 3
    for p in doc["photos"]:
        assert p["image"] in out
        want = "fitted_hand" if p["hand_fit"]["status"] == "ok" else "pad_model"
        assert all(t["press"] == want for t in p["fingertips"] if t["visible"])
    assert ", fitted hand]" in out and ", pad model: " in out


def test_locate_takes_the_landmarks_of_a_measurements_file(real, tmp_path, capsys):
    """`--landmarks measurements.json` (vpcalib measure's output): each fitted photo's landmarks_px,
    the same answer as those points given as an annotation file; failed photos give none."""
    from vpcalib.photos.landmarks import write_coco

    d, _ = real
    rng = np.random.default_rng(2)
    names = sorted(p.name for p in d.glob("image*.jpg"))[:3]
    pts = {n: rng.uniform(100, 300, (21, 2)) for n in names}
    for n in names:                       # the tips on the annotated fingertips, where marked
        tips = np.loadtxt(d / n.replace(".jpg", "_fingers.csv"), delimiter=",", ndmin=2)
        for k, i in enumerate((8, 12, 16, 20)):
            if tips[k][0] >= 0:
                pts[n][i] = tips[k]
    meas = {"format": "vpcalib.measurements", "version": 1,
            "photos": [{"image": n, "status": "ok", "landmarks_px": pts[n].tolist()} for n in names]
            + [{"image": "image999.jpg", "status": "failed", "message": "x"}]}
    (tmp_path / "m.json").write_text(json.dumps(meas))
    write_coco(tmp_path / "a.json", {n: (pts[n], np.full(21, 2)) for n in names})
    for src, out in (("m.json", "lm.json"), ("a.json", "la.json")):
        assert main(["locate", str(d), "--landmarks", str(tmp_path / src), "--out", str(tmp_path / out),
                     "--quiet"]) in (0, 3)
    capsys.readouterr()
    by = [{p["image"]: p for p in json.loads((tmp_path / o).read_text())["photos"]} for o in ("lm.json", "la.json")]
    for n in names:
        assert by[0][n]["status"] == by[1][n]["status"] == "ok"
        assert [(t.get("string"), t.get("fret")) for t in by[0][n]["fingertips"]] == \
            [(t.get("string"), t.get("fret")) for t in by[1][n]["fingertips"]]


def test_locate_reads_a_coco_landmarks_file_once(tmp_path, monkeypatch):
    """A JSON --landmarks file is parsed once, whether it is measure's output or COCO; a COCO
    file is still checked against the annotations schema."""
    import vpcalib.core.io as cio
    from vpcalib.core.errors import InputError
    from vpcalib.measure.locate import _landmarks
    from vpcalib.photos.landmarks import write_coco

    xy = np.tile([[100.0, 120.0]], (21, 1)) + np.arange(21)[:, None]
    write_coco(tmp_path / "a.json", {"p.jpg": (xy, np.full(21, 2))})
    (tmp_path / "bad.json").write_text(json.dumps({"images": [], "annotations": [{"keypoints": "x"}]}))
    parsed = []
    real_parse = cio.parse_json_text
    monkeypatch.setattr(cio, "parse_json_text", lambda text, path: parsed.append(path) or real_parse(text, path))
    got = _landmarks(tmp_path, tmp_path / "a.json", [])
    assert parsed == [str(tmp_path / "a.json")]
    assert np.allclose(got["p.jpg"][0], xy[[8, 12, 16, 20]]) and np.allclose(got["p.jpg"][1], xy[[7, 11, 15, 19]])
    with pytest.raises(InputError, match="bad.json"):
        _landmarks(tmp_path, tmp_path / "bad.json", [])


def test_locate_matches_a_typed_landmarks_name_to_a_macos_file_name(real, tmp_path, capsys):
    """A photo named on macOS (NFD: "e" + a combining accent), its landmarks keyed by the name as
    typed (NFC): found, as measure finds them (it said "no landmarks for this photo")."""
    import shutil
    import unicodedata

    from vpcalib.photos.landmarks import write_coco

    d, _ = real
    typed = "Akkord é"
    mac = unicodedata.normalize("NFD", typed)
    photos = tmp_path / "photos"
    photos.mkdir()
    for suffix in (".jpg", "_frets.csv", "_strings.csv"):
        shutil.copy(d / f"image102{suffix}", photos / f"{mac}{suffix}")
    xy = np.tile([[200.0, 150.0]], (21, 1)) + np.arange(21)[:, None]
    write_coco(tmp_path / "a.json", {f"{typed}.jpg": (xy, np.full(21, 2))})
    main(["locate", str(photos), "--landmarks", str(tmp_path / "a.json"), "--out", str(tmp_path / "l.json"),
          "--quiet"])
    capsys.readouterr()
    (ph,) = json.loads((tmp_path / "l.json").read_text())["photos"]
    assert ph["status"] == "ok", ph.get("message")


def test_neck_heading_points_from_the_nut_to_the_body_and_turns_round_for_a_mirrored_board():
    """The direction the detector turns the photo by (``detect_fretting_hand(neck_heading_px=)``):
    nut towards the body through the registration; for a board seen mirrored (the strings'
    order the other way about it) the opposite, so that a mirror photo is not turned upside down."""
    from vpcalib.measure.fitted_press import neck_heading_px

    neck = NeckGeometry()

    def reg(a):      # image px = a @ (x_mm, y_mm, 1)
        img_from_mm = np.vstack([a, [0.0, 0.0, 1.0]])
        return Registration(np.linalg.inv(img_from_mm), None, None, 0.1, 8, {})

    front = np.array([[-2.0, 0.0, 900.0], [0.0, 2.0, 300.0]])     # nut on the right, 6th string on top
    d = np.array(neck_heading_px(reg(front), neck))
    assert d[0] < 0 and abs(d[1]) < 1e-9 * abs(d[0])
    turned = np.array([[0.0, 1.0], [-1.0, 0.0]]) @ front[:, :2]     # the same photo a quarter turn round
    dt = np.array(neck_heading_px(reg(np.column_stack([turned, [300.0, 900.0]])), neck))
    np.testing.assert_allclose(dt, np.array([[0.0, 1.0], [-1.0, 0.0]]) @ d, atol=1e-6)
    mirror = front * np.array([[-1.0], [1.0]])                      # left for right: nut on the left
    mirror[0, 2] = 100.0
    np.testing.assert_allclose(neck_heading_px(reg(mirror), neck), d, atol=1e-6)
