"""Neck registration with no marks (line detection, vpcalib.photos.neck_detect) on the
real photos of ../shared/data/real/guitar-photos, scored against their marked frets."""
import json

import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.folder import _neck_for
from vpcalib.photos import neck_detect
from vpcalib.photos.camera import Camera
from vpcalib.photos.neck_detect import HAND_SIDE, neck_pose_from_lines, register_lines
from vpcalib.photos.neck_numbering import (
    HEADSTOCK_SP,
    MIN_WIRES,
    MIN_WIRES_CONFIRMED,
    NUT_CONTRAST,
    number_wires,
)
from vpcalib.photos.neck_pose import NeckMarkerLayout, image_to_neck_mm
from vpcalib.photos.neck_score import fret_errors, reference_marks, score_registration, string_errors
from vpcalib.photos.neck_wires import board_band, profile_wires, ridge_wires, wire_strength


@pytest.fixture(scope="module")
def real(guitar_photos):
    return guitar_photos


@pytest.fixture(scope="module")
def line_regs(real):
    import cv2

    from vpcalib.photos.detector import detect_fretting_hand

    d, doc = real
    neck = NeckGeometry()
    out = {}
    def hand(img):
        det = detect_fretting_hand(img)
        return None if det is None else det.landmarks.xy_px

    for ph in doc["photos"]:
        img = cv2.imread(str(d / ph["image"]))
        try:
            # as `vpcalib measure`: where the side alone was refused, the detected hand's knuckles
            out[ph["image"]] = neck_detect.register_lines_or_with_hand(img, neck, lambda img=img: hand(img))
        except InputError as e:                 # any other exception fails the test
            assert e.message and "\n" not in e.message
            out[ph["image"]] = e.message
    return out


def _fret_errors(reg, ph, neck):
    """Each marked wire's position along the neck (mapped by ``reg``) minus where its
    number puts it, in local fret spacings (the marks as renumbered by register_points)."""
    return fret_errors(reg, reference_marks(ph["points"], neck, ph["image_size"]), neck)


def test_line_registration_against_the_marked_frets(real, line_regs):
    """Goals (issue 18): registered >= 60 %, and >= 90 % of the registered photos' fret
    marks within a quarter fret spacing. Measured: 29 of 60 registered (48 %; even-numbered
    14/30, odd 15/30; the 60 % goal is NOT met; round 12: image123, a close-up of the nut and
    two wires, gained by three wires where the strings confirm them (MIN_WIRES_CONFIRMED),
    148 of 148 marks within a quarter spacing; 28 of 60 before; round 11: image12 and image174 gained by the
    strings' convergence confirming a steep perspective, 146 of 146 marks within a quarter
    spacing; 26 of 60 before, even 12; round 10: image30 and image87 gained on their
    copy turned half a turn (``neck_detect.TURNS``), 136 of 136 marks within a quarter spacing;
    24 of 60 before, even 11, odd 13; round 8: image84 and image9 gained by the
    treble side from the detected hand's knuckles where the skin beside the neck could not
    tell it (on the 22 the skin registers, the knuckles give the same side); round 7: image129 and image180 gained by the
    magnified body end read where the headstock shows beyond the nut; round 6: image168 gained by the board's edges
    from the wires' extent; round 5: image90 and image15 gained by the
    profile wires, image99 lost to the nut-contrast check; 14 before the ridge wires at the best
    tilt, the nut's wide-bar profile and wire 1 allowed hidden), 121 of 121 marks within a
    quarter spacing (127 of 127 with round 8), no photo wrong by more than a fret, and the
    strings at the nut right (each marked string within half a spacing, median) on all 24.
    The floors below guard what is reached."""
    d, doc = real
    neck = NeckGeometry()
    ok = {k: r for k, r in line_regs.items() if not isinstance(r, str)}
    good = tot = wrong = strings_ok = 0
    for ph in doc["photos"]:
        if ph["image"] not in ok:
            continue
        err = _fret_errors(ok[ph["image"]], ph, neck)
        good += int(np.sum(np.abs(err) < 0.25))
        tot += len(err)
        wrong += bool(np.max(np.abs(err)) > 1.0)
        # the bass side: the marked 6th string at the nut maps to the 6th-string half
        s6 = [p for p in ph["points"] if p["kind"] == "nut_string" and p["string"] == 6]
        if s6:
            assert image_to_neck_mm(np.array([s6[0]["xy_px"]], float), ok[ph["image"]])[0, 1] < 0
        # the median of their sizes: a mirrored read fails
        strings_ok += bool(np.median(np.abs(string_errors(ok[ph["image"]], ph["points"], neck))) < 0.5)
    print(f"line detection: registered {len(ok)} of {len(line_regs)}; marks within 1/4 spacing "
          f"{good}/{tot}; photos wrong by more than a fret: {wrong}; strings right at the nut "
          f"{strings_ok}/{len(ok)}")
    assert len(line_regs) == 60
    assert len(ok) >= 29
    assert sum(r.extra.get("side_from") == "hand" for r in ok.values()) >= 2
    assert good / tot >= 0.95
    assert wrong == 0                                   # no registered photo a fret off
    assert strings_ok == len(ok)                        # none a string off either


def test_line_refusals_are_one_line_reasons(line_regs):
    reasons = [r for r in line_regs.values() if isinstance(r, str)]
    assert reasons and all(len(r) < 200 for r in reasons)
    assert any("ambiguous" in r for r in reasons)       # the numbering refusal is used


def test_blank_odd_or_gray_photos_are_refused_in_one_line(real, line_regs):
    import cv2

    neck = NeckGeometry()
    with pytest.raises(InputError, match="segments|string-like"):
        register_lines(np.full((240, 320, 3), 128, np.uint8), neck)
    with pytest.raises(InputError, match="8-bit"):
        register_lines(np.zeros((240, 320, 3), np.float32), neck)
    d, _ = real
    name = next(k for k, r in line_regs.items() if not isinstance(r, str))
    gray = cv2.imread(str(d / name), cv2.IMREAD_GRAYSCALE)
    with pytest.raises(InputError, match="gray photo") as e:
        register_lines(gray, neck)
    assert e.value.reason == HAND_SIDE          # the hand's knuckles may lift it: measure retries by this code
    res = neck_pose_from_lines(gray, neck, Camera(np.eye(3), np.zeros(5), gray.shape[::-1]))
    assert not res.ok and res.reason == HAND_SIDE and "gray photo" in res.message
    with pytest.raises(InputError, match="segments|string-like") as e:
        register_lines(np.full((240, 320, 3), 128, np.uint8), neck)
    assert e.value.reason == ""


def test_the_retry_with_the_hand_keeps_the_wires_found(real, line_regs, monkeypatch):
    """register_lines again with the hand's knuckles after a HAND_SIDE refusal, with the first
    call's memo: the segments and wires are not found again (only the side and the fits after
    it are redone), and the registration is the one a fresh call with the hand makes."""
    import cv2

    d, _ = real
    neck = NeckGeometry()
    name = next(k for k, r in line_regs.items() if not isinstance(r, str))
    gray = cv2.imread(str(d / name), cv2.IMREAD_GRAYSCALE)       # gray: the side needs the hand
    memo = {}
    with pytest.raises(InputError) as e:
        register_lines(gray, neck, memo=memo)
    assert e.value.reason == HAND_SIDE
    s, _ = memo["small"]
    _, _, e_dir, nrm, band, _ = memo["axes"]
    # knuckles 1.2 band widths beside the band's centre line, in the photo's own pixels
    off = 0.5 * (band[0] + band[1]) + 1.2 * (band[1] - band[0])
    hand = np.full((21, 2), np.nan)
    hand[[5, 9, 13, 17]] = [(t * e_dir + off * nrm) / s for t in (100.0, 120.0, 140.0, 160.0)]
    calls = []
    for f in ("find_segments", "lsd_wires", "ridge_wires"):
        monkeypatch.setattr(neck_detect, f, lambda *a, _f=getattr(neck_detect, f), _n=f: calls.append(_n) or _f(*a))

    def outcome(**kw):
        try:
            reg = register_lines(gray, neck, hand_px=hand, **kw)
        except InputError as ex:
            return ex.message
        return reg.H_img_to_neck, reg.extra["points"], reg.extra["side_from"]

    again = outcome(memo=memo)
    assert calls == []                                     # nothing found twice
    fresh = outcome()
    assert "find_segments" in calls and "lsd_wires" in calls
    assert type(again) is type(fresh)
    if isinstance(fresh, str):
        assert again == fresh
    else:
        assert np.array_equal(again[0], fresh[0]) and again[1:] == fresh[1:] and fresh[2] == "hand"


def test_pose_from_lines_with_a_known_camera(real, line_regs):
    """vpcalib measure's path: the line registration's wire points posed with a camera."""
    import cv2

    d, _ = real
    name = next(k for k, r in line_regs.items() if not isinstance(r, str))
    img = cv2.imread(str(d / name))
    h, w = img.shape[:2]
    f = float(np.hypot(w, h))
    cam = Camera(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), np.zeros(5), (w, h))
    res = neck_pose_from_lines(img, NeckGeometry(), cam, where=name)
    assert res.method == "lines"
    assert res.ok or "refused" in res.message
    bad = neck_pose_from_lines(np.zeros((200, 300, 3), np.uint8), NeckGeometry(), cam)
    assert not bad.ok and bad.message.startswith("line detection refused")


def test_locate_uses_line_detection_and_says_so(real, tmp_path, capsys):
    d, _ = real
    rc = main(["locate", str(d), "--registration", "lines", "--out", str(tmp_path / "l.json"), "--quiet"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    doc = json.loads((tmp_path / "l.json").read_text())
    ok = [p for p in doc["photos"] if p["status"] == "ok"]
    assert rc == (3 if len(ok) < len(doc["photos"]) else 0)
    assert ok and all(p["registration"]["method"] == "lines" for p in ok)
    assert len([ln for ln in cap.err.splitlines() if ln.strip()]) == len(doc["photos"]) - len(ok)


def test_measure_neck_source_falls_back_to_line_detection(real, line_regs, tmp_path):
    """vpcalib measure (measure/folder.py _neck_for): no neck.json, no ArUco strips, no
    marks -> the photo's lines; a blank photo: not found, the reason says line detection."""
    import cv2

    d, _ = real
    neck = NeckGeometry()
    name = next(k for k, r in line_regs.items() if not isinstance(r, str))
    (tmp_path / name).write_bytes((d / name).read_bytes())        # the photo alone, no marks
    img = cv2.imread(str(tmp_path / name))
    h, w = img.shape[:2]
    f = float(np.hypot(w, h))
    cam = Camera(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]), np.zeros(5), (w, h))
    res = _neck_for(tmp_path / name, img, cam, NeckMarkerLayout.default(neck), neck, {})
    assert res.method == "lines" and res.ok, res.message
    blank = np.full((240, 320, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / "blank.png"), blank)
    res = _neck_for(tmp_path / "blank.png", blank, cam, NeckMarkerLayout.default(neck), neck, {})
    assert not res.ok and "line detection refused" in res.message


def _synthetic_wires(ns, c=0.0, px_mm=3.0):
    """Wires of frets ``ns`` along u (e = x axis), u = 150 + px_mm x / (1 + c x): c > 0
    shrinks the body end (the perspective of a neck going away), c < 0 magnifies it."""
    neck = NeckGeometry()
    x = np.array([float(neck.fret_x(n)) for n in ns])
    u = 150.0 + px_mm * x / (1.0 + c * x)
    bw = px_mm * 2 * float(neck.half_width(float(neck.fret_x(3))))
    lines = np.array([[[v, 100.0], [v, 100.0 + bw]] for v in u])
    return u, np.full(len(u), bw), lines, bw


def test_numbering_synthetic_wires():
    """neck_numbering on exact wire positions: the right end numbered (wire 1 may be
    missing), the reversed reading refused as backwards, and a perspective that would
    need the body end magnified (> MAX_SCALE_RATIO) or much shrunk (< MIN_SCALE_RATIO)
    refused; a magnified body end (a neck coming towards the camera) is read where the
    headstock shows beyond the nut (HEADSTOCK_SP), refused where the nut is at the photo's
    edge."""
    neck, e, shape = NeckGeometry(), np.array([1.0, 0.0]), (600, 2400)
    for ns in (list(range(8)), [0, 2, 3, 4, 5, 6]):
        u, sup, lines, bw = _synthetic_wires(ns, c=4e-4)
        wires, _, checks = number_wires(u, sup, lines, bw, neck, False, e, shape)
        assert sorted(wires) == ns and 0.65 <= checks["scale_ratio"] <= 1.075
        with pytest.raises(InputError, match="backwards"):
            number_wires(u, sup, lines, bw, neck, True, e, shape)
    u, sup, lines, bw = _synthetic_wires(range(10), c=-4e-4)       # the nut 1.4 fret-1 spacings in
    wires, _, checks = number_wires(u, sup, lines, bw, neck, False, e, shape)
    assert sorted(wires) == list(range(10)) and checks["scale_ratio"] > 1.2
    assert checks["headstock_sp"] >= HEADSTOCK_SP
    with pytest.raises(InputError, match="backwards"):
        number_wires(u, sup, lines, bw, neck, True, e, shape)
    with pytest.raises(InputError, match="backwards"):                 # the nut 0.46 spacings in
        number_wires(u - 100.0, sup, lines - [100.0, 0.0], bw, neck, False, e, shape)
    with pytest.raises(InputError, match="a fret off"):
        number_wires(*_synthetic_wires(range(6), c=2e-3), neck, False, e, shape)


def _synthetic_widths(c=0.0, px_mm=3.0):
    """The band's width ratio (ua, ub) -> width(ub) / width(ua) of :func:`_synthetic_wires`'s
    neck seen through the same perspective: across the neck the scale goes as 1 / (1 + c x)."""
    neck = NeckGeometry()

    def x_of(u):
        v = (u - 150.0) / px_mm
        return v / (1.0 - c * v)

    def width(u):
        return float(neck.half_width(x_of(u))) / (1.0 + c * x_of(u))

    return lambda ua, ub: width(ub) / width(ua)


def test_string_convergence_measures_how_the_board_widens():
    """The strings as a pencil of lines broken into segments (0.1 px noise at their ends, and
    two stray segments): the band's width ratio along the neck comes back within 3 % (exact
    without the noise); parallel strings give 1; too few segments, or one string's alone, give
    None."""
    from vpcalib.photos.neck_wires import string_convergence

    e, nrm, shape = np.array([1.0, 0.0]), np.array([0.0, 1.0]), (600, 1200)
    rng = np.random.default_rng(0)

    def segments(u_v):
        seg = []
        for w_at_0 in np.linspace(120.0, 180.0, 6):          # where each string crosses u = 0
            for u0 in np.arange(0.0, 1000.0, 160.0):
                u1 = u0 + 150.0
                w = [150.0 + (w_at_0 - 150.0) * (uu - u_v) / (0.0 - u_v) for uu in (u0, u1)]
                seg.append([u0, w[0] + rng.normal(0, 0.1), u1, w[1] + rng.normal(0, 0.1)])
        seg += [[100.0, 130.0, 160.0, 133.0], [500.0, 170.0, 560.0, 166.0]]   # other lines
        return np.array(seg)

    f = string_convergence(segments(-2000.0), e, nrm, (110.0, 190.0), shape)
    assert f(0.0, 1000.0) == pytest.approx(1.5, rel=0.03)    # (1000 + 2000) / (0 + 2000)
    assert f(1000.0, 0.0) == pytest.approx(1 / 1.5, rel=0.03)
    assert string_convergence(segments(-1e9), e, nrm, (110.0, 190.0), shape)(0.0, 1000.0) == pytest.approx(1, abs=0.03)
    assert string_convergence(segments(-2000.0)[:12], e, nrm, (110.0, 190.0), shape) is None
    one_string = np.concatenate([segments(-2000.0)[:7]] * 4)   # 28 segments of the 6th string alone
    assert string_convergence(one_string, e, nrm, (110.0, 190.0), shape) is None


def test_strings_confirm_or_refuse_the_numberings_perspective():
    """A neck coming steeply towards the camera (the body end magnified 1.5x over frets 0-6,
    beyond what the headstock in view allows the fret spacing alone): refused from the
    spacing alone, read where the strings' convergence shows the same perspective, and
    refused where the strings show none (the board's width then 0.8x what the numbering
    implies) or when read backwards."""
    neck, e, shape = NeckGeometry(), np.array([1.0, 0.0]), (600, 2400)
    u, sup, lines, bw = _synthetic_wires(range(7), c=-1e-3)
    bw, sup = 1.1 * bw, 1.1 * sup                           # the board's width at its widest
    with pytest.raises(InputError, match="magnified 1.5"):
        number_wires(u, sup, lines, bw, neck, False, e, shape)
    wires, _, checks = number_wires(u, sup, lines, bw, neck, False, e, shape, widths=_synthetic_widths(c=-1e-3))
    assert sorted(wires) == list(range(7)) and checks["scale_ratio"] > 1.45
    assert abs(checks["width_misfit"]) < 0.01
    with pytest.raises(InputError, match="more than the strings show"):
        number_wires(u, sup, lines, bw, neck, False, e, shape, widths=lambda ua, ub: 1.0)
    with pytest.raises(InputError, match="more than the strings show"):
        number_wires(u, sup, lines, bw, neck, True, e, shape, widths=_synthetic_widths(c=-1e-3))
    # a numbering the spacing alone reads is read the same with the strings agreeing
    u, sup, lines, bw = _synthetic_wires(range(8), c=4e-4)
    wires, _, checks = number_wires(u, sup, lines, bw, neck, False, e, shape, widths=_synthetic_widths(c=4e-4))
    assert sorted(wires) == list(range(8)) and abs(checks["width_misfit"]) < 0.01


def test_three_wires_read_only_where_the_strings_confirm_them():
    """A close-up of the first frets: the nut and wires 1 and 2 alone. Refused at the default
    minimum (MIN_WIRES); with MIN_WIRES_CONFIRMED read where the strings' convergence agrees
    with the numbering's perspective, refused where it is not measured or shows another one
    (the strings widening 30 % over two frets); with wire 2 hidden (the nut, wires 1 and 3) read
    as such (three lines fit any 1-D map: the perspective check decides between the gaps); with
    the nut hidden, refused by the nut's contrast."""
    assert MIN_WIRES_CONFIRMED == 3 < MIN_WIRES
    neck, e, shape = NeckGeometry(), np.array([1.0, 0.0]), (600, 2400)
    u, sup, lines, bw = _synthetic_wires([0, 1, 2], c=4e-4)
    agree = _synthetic_widths(c=4e-4)
    with pytest.raises(InputError):
        number_wires(u, sup, lines, bw, neck, False, e, shape, widths=agree)
    wires, _, checks = number_wires(u, sup, lines, bw, neck, False, e, shape, widths=agree, min_wires=3)
    assert sorted(wires) == [0, 1, 2] and abs(checks["width_misfit"]) < 0.01
    for widths in (None, lambda ua, ub: 1.3):
        with pytest.raises(InputError, match="do not confirm|more than the strings show"):
            number_wires(u, sup, lines, bw, neck, False, e, shape, widths=widths, min_wires=3)
    u, sup, lines, bw = _synthetic_wires([0, 1, 3], c=4e-4)
    wires, _, _ = number_wires(u, sup, lines, bw, neck, False, e, shape, widths=agree, min_wires=3)
    assert sorted(wires) == [0, 1, 3]
    # the nut hidden (wires 1-3 alone, alike): refused by the nut's contrast, as with more wires
    import cv2

    u, sup, lines, bw = _synthetic_wires([1, 2, 3], c=4e-4)
    img = np.full(shape, 60, np.uint8)
    for v in u:
        cv2.line(img, (int(round(v)), 100), (int(round(v)), int(100 + bw)), 200, 2)
    with pytest.raises(InputError, match="may be a fret wire"):
        number_wires(u, sup, lines, bw, neck, False, e, shape, lambda ln, sp: wire_strength(img, ln, e, sp),
                     widths=agree, min_wires=3)


def test_large_photo_registered_in_its_own_pixels(real, line_regs, monkeypatch):
    """A photo over the working resolution (WORK_SIDE_PX) is registered on a scaled copy
    and returned in its own pixels: with WORK_SIDE_PX at half a photo's side, its
    registration maps its marks exactly where the half-size photo's registration maps
    the halved marks."""
    import cv2

    d, doc = real
    neck = NeckGeometry()
    done = 0
    for ph in doc["photos"]:
        if isinstance(line_regs[ph["image"]], str) or max(ph["image_size"]) % 2:
            continue
        img = cv2.imread(str(d / ph["image"]))
        half = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        try:
            reg_half = register_lines(half, neck)
        except InputError:
            continue
        monkeypatch.setattr(neck_detect, "WORK_SIDE_PX", max(img.shape[:2]) // 2)
        reg = register_lines(img, neck)
        monkeypatch.undo()
        marks = np.array([p["xy_px"] for p in ph["points"] if p["kind"] == "fret_edge"], float)
        np.testing.assert_allclose(image_to_neck_mm(marks, reg), image_to_neck_mm(0.5 * marks, reg_half),
                                   atol=1e-6)
        pts = np.array([p["xy_px"] for p in reg.extra["points"]])
        half_pts = np.array([p["xy_px"] for p in reg_half.extra["points"]])
        np.testing.assert_allclose(pts, 2 * half_pts, atol=1e-6)
        assert reg.rms_px == pytest.approx(2 * reg_half.rms_px)
        done += 1
        if done == 2:
            break
    assert done == 2


def test_a_clean_wire_is_not_taken_for_a_hidden_nut():
    """The known gap (docs/neck.md): with the nut and wire 1 out of view or hidden, a clean
    wire 2 passes every geometric nut check and the numbering comes out a fret low (the
    pattern is self-similar). The nut's contrast (a wide bright bar, wire_strength) must
    then stand out from the wires' (NUT_CONTRAST): on a synthetic board, the nut and its
    wires read right, and the wires alone (from wire 2) are refused, not numbered from 0."""
    import cv2

    neck, e, shape = NeckGeometry(), np.array([1.0, 0.0]), (400, 2400)
    u, sup, lines, bw = _synthetic_wires(range(9), c=4e-4)
    img = np.full(shape, 60, np.uint8)
    sp1 = float(u[1] - u[0])
    cv2.rectangle(img, (int(u[0] - 0.06 * sp1), 100), (int(u[0] + 0.06 * sp1), int(100 + bw)), 220, -1)
    for v in u[1:]:
        cv2.line(img, (int(round(v)), 100), (int(round(v)), int(100 + bw)), 200, 2)

    def strength(lines_, sp_px):
        return wire_strength(img, lines_, e, sp_px)

    wires, _, checks = number_wires(u, sup, lines, bw, neck, False, e, shape, strength)
    assert sorted(wires) == list(range(9)) and checks["nut_contrast"] >= NUT_CONTRAST
    img[:, : int(u[1] + 0.5 * (u[2] - u[1]))] = 60        # nut and wire 1 gone: wire 2 first
    u2, sup2, lines2 = u[2:], sup[2:], lines[2:]
    wrong, _, _ = number_wires(u2, sup2, lines2, bw, neck, False, e, shape)   # geometry alone
    assert sorted(wrong) == list(range(7))                                     # ... a fret low
    with pytest.raises(InputError, match="may be a fret wire"):
        number_wires(u2, sup2, lines2, bw, neck, False, e, shape, strength)


def test_profile_wires_find_wires_broken_by_fingers():
    """profile_wires (the fallback where the wires found do not register): wires seen on
    only a third of the band each (fingers over the rest) are too broken for the ridge
    share (RIDGE_SHARE of the band) but stand out in the profile summed across the
    strings; a flat board gives none."""
    import math

    u, _, _, bw = _synthetic_wires(range(8), c=4e-4)
    img = np.full((400, 2400), 60, np.uint8)
    e, nrm, band = np.array([1.0, 0.0]), np.array([0.0, 1.0]), (100.0, 100.0 + bw)
    assert profile_wires(img, e, nrm, band, 0.0)[0].size == 0
    for i, v in enumerate(u):
        y0 = 100 + (i % 3) * bw / 3                      # a different third of each wire
        img[int(y0): int(y0 + bw / 3), int(round(v)) - 1: int(round(v)) + 1] = 200
    assert ridge_wires(img, e, nrm, band, 0.0)[0].size == 0
    found = profile_wires(img, e, nrm, band, math.radians(0.0))[0]
    assert len(found) == len(u)
    np.testing.assert_allclose(found, u, atol=2.0)


def test_board_band_from_the_wires_extent():
    """board_band (the fallback where the band from the strings does not register): a band
    that takes in a hand above the board (here a flat bright strip as wide as the board)
    makes the nut span only half of it, and the numbering refuses the nut; the wires'
    extent gives the board's edges back, and on them the nut spans the board and the wires
    are numbered from it."""
    import cv2

    neck, e, nrm = NeckGeometry(), np.array([1.0, 0.0]), np.array([0.0, 1.0])
    u, _, _, bw = _synthetic_wires(range(9), c=4e-4)
    shape = (500, 2400)
    img = np.full(shape, 60, np.uint8)
    top = 150.0
    img[int(top - bw): int(top)] = 170                         # the hand above the board
    sp1 = float(u[1] - u[0])
    cv2.rectangle(img, (int(u[0] - 0.06 * sp1), int(top)), (int(u[0] + 0.06 * sp1), int(top + bw)), 220, -1)
    for v in u[1:]:
        cv2.line(img, (int(round(v)), int(top)), (int(round(v)), int(top + bw)), 200, 2)
    wide = (top - bw, top + bw)
    uw, sw, lw = ridge_wires(img, e, nrm, wide, 0.0)
    with pytest.raises(InputError, match="nut is not seen"):
        number_wires(uw, sw, lw, wide[1] - wide[0], neck, False, e, shape)
    b0, b1 = board_band(img, e, nrm, wide, uw, 0.0)
    assert abs(b0 - top) < 0.05 * bw and abs(b1 - (top + bw)) < 0.05 * bw
    ub, sb, lb = ridge_wires(img, e, nrm, (b0, b1), 0.0)
    wires, _, _ = number_wires(ub, sb, lb, b1 - b0, neck, False, e, shape)
    assert sorted(wires) == list(range(9))


def test_inlay_dots_number_the_wires_without_the_nut(monkeypatch):
    """The inlay-dot cue (neck_inlays; off by default, DOTS: on the real photos it numbers
    none more, docs/neck.md): on a synthetic board whose nut and wire 1 are out of the
    photo, the wires' spacing alone cannot be numbered (wire 2 is refused as a nut: it
    does not stand out), and the dots found in spaces 3 5 7 9 (SimpleBlobDetector on each
    space resampled) number them from wire 2; without the dots the photo is refused."""
    import cv2

    from vpcalib.photos.neck_inlays import dot_shifts, space_dots

    neck, e, nrm = NeckGeometry(), np.array([1.0, 0.0]), np.array([0.0, 1.0])
    x = np.array([float(neck.fret_x(n)) for n in range(0, 11)])
    u_all = -260.0 + 5.0 * x / (1.0 + 4e-4 * x)        # the nut and wire 1 left of the photo
    bw = 5.0 * 2 * float(neck.half_width(float(neck.fret_x(3))))
    shape = (int(bw + 200), 2400)
    top = 100.0
    img = np.full(shape, 60, np.uint8)
    for j in range(6):                                 # the strings
        y = int(round(top + (j + 0.5) * bw / 6))
        img[y, :] = 150
    for v in u_all[2:]:
        cv2.line(img, (int(round(v)), int(top)), (int(round(v)), int(top + bw)), 200, 2)
    for n in (3, 5, 7, 9):
        c = 0.5 * (u_all[n - 1] + u_all[n])
        cv2.circle(img, (int(round(c)), int(round(top + bw / 2))), int(0.1 * (u_all[n] - u_all[n - 1])), 230, -1)
    assert u_all[1] < 0 < u_all[2]
    u = u_all[2:]
    lines = np.array([[[v, top], [v, top + bw]] for v in u])
    sup = np.full(len(u), bw)
    band = (top, top + bw)
    # the dots, measured in the spaces between the wires found
    dots, seen = space_dots(img, e, nrm, band, 0.0, u)
    np.testing.assert_array_equal(dots, [1 if n in (3, 5, 7, 9) else 0 for n in range(3, 11)])
    assert (2, 1, 4) in dot_shifts(dots, seen, 1, range(0, 13))     # first space labelled 1 + shift 2
    monkeypatch.setattr(neck_detect, "DOTS", False)
    with pytest.raises(InputError):
        neck_detect._number(img, u, sup, lines, bw, neck, e, nrm, band, 0.0)
    monkeypatch.setattr(neck_detect, "DOTS", True)
    wires, _, checks = neck_detect._number(img, u, sup, lines, bw, neck, e, nrm, band, 0.0)
    assert sorted(wires) == list(range(2, 11)) and checks["inlay_dots"]


def test_hand_side_from_the_knuckles_beside_the_band():
    """The knuckles' median, in band widths from the band's centre line: beside it (0.5-3) gives
    their side, on the band or far off (another neck, another hand) gives none."""
    from vpcalib.photos.neck_detect import HAND_SIDE_BANDS, _hand_side

    nrm, band = np.array([0.0, 1.0]), (100.0, 140.0)          # a horizontal band, 40 px wide
    hand = np.full((21, 2), np.nan)
    for off_bands, want in ((1.2, 1), (-1.2, -1), (0.1, 0), (8.8, 0), (-HAND_SIDE_BANDS[1] - 0.1, 0)):
        hand[[5, 9, 13, 17]] = [[x, 120.0 + 40.0 * off_bands] for x in (200, 220, 240, 260)]
        assert _hand_side(hand, nrm, band) == want, off_bands
    assert _hand_side(None, nrm, band) == 0
    hand[[5, 9, 13]] = np.nan                                  # one knuckle is not enough
    assert _hand_side(hand, nrm, band) == 0


def test_a_line_registration_gives_a_neck_pose_that_agrees_with_the_marks(real, line_regs):
    """``vpcalib measure`` fits the neck pose (in each candidate camera of a photo of unknown
    camera) to :func:`neck_detect.pose_points`, the wire-string crossings the registration stands
    for. Fitted to the coarse fit's wire ends at the band's edges (``extra["points"]``), as it
    was, a pose was found on 8 of the 26 registered photos (the others' fits 5-18 px RMS,
    refused above 3.6-6.4 px), and the rest got no (string, fret). Measured: a pose on 24 of 26;
    none wrong against the marked frets and strings (24 of 28 with round 11's two, which get
    none)."""
    from vpcalib.measure.intrinsics import photo_cameras
    from vpcalib.photos.neck_pose import register_points

    d, doc = real
    neck = NeckGeometry()
    posed = wrong = old = 0
    ok = {k: r for k, r in line_regs.items() if not isinstance(r, str)}
    for ph in doc["photos"]:
        if ph["image"] not in ok:
            continue
        reg = ok[ph["image"]]
        cams, _ = photo_cameras(d / ph["image"], tuple(ph["image_size"]))   # as measure has them

        def pose(points):
            for cam in cams:
                try:
                    return register_points(points, neck, cam, renumber=False)
                except InputError:
                    pass

        got = pose(neck_detect.pose_points(reg, neck))
        old += pose(reg.extra["points"]) is not None
        if got is None:
            continue
        posed += 1
        assert got.pose is not None and got.extra["model"] == "pose"
        wrong += score_registration(got, reference_marks(ph["points"], neck, ph["image_size"]), neck)["wrong"]
    print(f"line registrations with a neck pose: {posed} of {len(ok)} ({old} from the wire ends), {wrong} wrong")
    assert posed >= 22 and posed >= old + 12
    assert wrong == 0
