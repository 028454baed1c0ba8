"""Neck registration from marked frets and strings on real photos
(../shared/data/real/guitar-photos, CSV layout), and its bad-input errors."""
import json

import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.neck_lines import refine_with_strings
from vpcalib.photos.neck_pose import image_to_string_fret, register_points


@pytest.fixture(scope="module")
def real(guitar_photos):
    return guitar_photos


def annotated_fret(tip, points):
    """The fret interval of an image point from the annotation alone: the wires are
    taken as lines through their marks parallel to the nut (the strings' marks);
    n = between wire n-1 and n (0 = nut). None beyond the last marked wire."""
    nut = np.array([p["xy_px"] for p in points if p["kind"] == "nut_string"])
    marks = [np.array(p["xy_px"]) for p in points if p["kind"] == "fret_edge"]
    c = nut.mean(0)
    d = np.linalg.svd(nut - c)[2][0]
    nrm = np.array([-d[1], d[0]])
    nrm = nrm if np.dot(marks[0] - c, nrm) > 0 else -nrm
    along = [0.0] + [float(np.dot(m - c, nrm)) for m in marks]
    t = float(np.dot(np.asarray(tip) - c, nrm))
    if t < 0:
        return 0
    return next((k for k in range(1, len(along)) if t <= along[k]), None)


def test_every_real_photo_registered_or_refused_in_one_line(real, tmp_path, capsys):
    d, doc = real
    rc = main(["camera", "--points", str(d), "--out", str(tmp_path / "neck.json"), "--quiet"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    out = json.loads((tmp_path / "neck.json").read_text())
    photos = out["photos"]
    assert len(photos) == len(doc["photos"]) == 60
    refused = [p for p in photos if p["status"] != "ok"]
    assert rc == (3 if refused else 0)                   # partial, as measure, where one is refused
    err = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(err) == len(refused)                      # one line per refused photo
    for p in refused:
        assert sum(ln.startswith(p["image"] + ":") for ln in err) == 1 and p["message"]
    ok = [p for p in photos if p["status"] == "ok"]
    assert len(ok) >= 55, f"only {len(ok)} of 60 registered"
    for p in ok:
        W, H = p["image_size"]
        assert p["rms_px"] <= max(3.0, 0.006 * np.hypot(W, H))
    print(f"registered {len(ok)} of {len(photos)}; refused: {[(p['image'], p['message']) for p in refused]}")


@pytest.mark.parametrize("refine", [False, True])
def test_fingertip_fret_agreement_with_annotated_frets(real, refine):
    """The fingertip's fret from the registration (marks alone, or refitted to the
    strings seen in the photo) equals the fret interval of the annotated fret marks
    on >= 95 % of tips, on photos whose fret marks are complete (no wire renumbered,
    no repeated mark) and reach past the tip."""
    import cv2

    d, doc = real
    neck = NeckGeometry()
    agree = n = 0
    for ph in doc["photos"]:
        try:
            reg = register_points(ph["points"], neck, image_size=ph["image_size"])
        except InputError:
            continue
        if refine:
            reg = refine_with_strings(cv2.imread(str(d / ph["image"])), reg, neck, reg.extra["points"])
            assert reg.rms_px <= reg.extra["refuse_px"]
        if reg.extra.get("note") or ph.get("message"):
            continue
        for tip in doc["_fingertips"][ph["image"]]:
            if not np.isfinite(tip[0]):
                continue
            want = annotated_fret(tip, ph["points"])
            if want is None:
                continue
            n += 1
            agree += image_to_string_fret(tip[None], reg, neck)[0].fret == want
    print(f"fret agreement (refine={refine}) {agree}/{n} = {agree / n:.1%}")
    assert n >= 100 and agree / n >= 0.95


def test_bad_points_input_clean_errors(real, tmp_path, capsys):
    d, doc = real
    neck = NeckGeometry()
    # a CSV of the wrong shape
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "image1.jpg").write_bytes((d / "image3.jpg").read_bytes())
    (bad / "image1_frets.csv").write_text("1,2,3\n4,5,6\n")
    (bad / "image1_strings.csv").write_text("1,2\n" * 6)
    rc = main(["camera", "--points", str(bad), "--out", str(tmp_path / "n.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "2 columns" in err[0]
    # collinear points
    pts = [{"kind": "fret_edge", "fret": n, "edge": "bass", "xy_px": [10.0 * n, 5.0]} for n in range(1, 7)]
    with pytest.raises(InputError, match="one line"):
        register_points(pts, neck)
    # a photo with 2 marks, through the CLI: one line, exit 2
    two = {"format": "vpcalib.neck_points", "version": 1,
           "photos": [{"image": "x.jpg", "image_size": [640, 480], "points": doc["photos"][0]["points"][:2]}]}
    (tmp_path / "two.json").write_text(json.dumps(two))
    rc = main(["camera", "--points", str(tmp_path / "two.json"), "--out", str(tmp_path / "n.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "need at least 4" in err[0]
    # marks that cannot fit the neck (strings numbered the wrong way round, frets jumbled): refused
    ph = doc["photos"][1]
    jumbled = [dict(p, fret=[5, 1, 4, 2, 3, 6, 7, 8, 9, 10, 11, 12][k]) if p["kind"] == "fret_edge" else p
               for k, p in enumerate(ph["points"])]
    with pytest.raises(InputError, match="px RMS"):
        register_points(jumbled, neck, image_size=ph["image_size"], renumber=False)


def _mirror_photo(src, dst) -> None:
    """A real photo and its marks mirrored left-right: how a left-handed player on a
    left-handed guitar looks (the mirror image of a right-handed one)."""
    import cv2

    img = cv2.imread(str(src))
    w = img.shape[1]
    cv2.imwrite(str(dst / src.name), img[:, ::-1])
    for kind in ("frets", "strings", "fingers"):
        f = src.with_name(f"{src.stem}_{kind}.csv")
        rows = [ln.split(",") for ln in f.read_text().split()]
        (dst / f.name).write_text("".join(f"{w - 1 - float(x):.3f},{y}\n" if float(x) >= 0 else f"{x},{y}\n"
                                          for x, y in rows))


def test_a_mirrored_neck_faces_away_from_the_camera(real, tmp_path):
    """board_facing: every real photo's marked neck registers facing the camera; the same marks
    mirrored (a left-handed guitar) register only as the board seen from behind."""
    import cv2

    from vpcalib.measure.intrinsics import camera_from_focal_35mm
    from vpcalib.photos.neck_csv import csv_photo_points
    from vpcalib.photos.neck_pose import board_facing

    src = real[0]
    for n in (3, 9, 18, 27):
        p = src / f"image{n}.jpg"
        _mirror_photo(p, tmp_path)
        h, w = cv2.imread(str(p)).shape[:2]
        cam = camera_from_focal_35mm(28.0, (w, h))
        a = register_points(csv_photo_points(p)[0], NeckGeometry(), cam)
        b = register_points(csv_photo_points(tmp_path / p.name)[0], NeckGeometry(), cam)
        assert board_facing(a.pose) > 0.5 and board_facing(b.pose) < -0.5, n


@pytest.mark.slow
def test_a_left_handed_guitar_is_measured_without_its_neck_and_says_why(real, tmp_path):
    """vpcalib measure on mirrored real photos (a left-handed player: right fretting hand,
    mirrored neck): the neck's pose would see the board from behind, so it is not used and the
    photo says why; the right hand is mirrored and fitted as the model's left one (status ok).
    The unmirrored photos keep their neck."""
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.photos.neck_pose import MIRRORED_NECK

    names = ("image21.jpg", "image84.jpg")
    labels = json.loads((real[0] / "labels.json").read_text())
    for d, mirror in ((tmp_path / "left", True), (tmp_path / "right", False)):
        d.mkdir()
        for n in names:
            if mirror:
                _mirror_photo(real[0] / n, d)
            else:
                for f in real[0].glob(n[:-4] + "*"):
                    (d / f.name).write_bytes(f.read_bytes())
        (d / "labels.json").write_text(json.dumps({n: labels[n] for n in names}))
    left = measure_folder(tmp_path / "left", None, MeasureOptions(landmarks="detector"))
    right = measure_folder(tmp_path / "right", None, MeasureOptions(landmarks="detector"))
    for ph in left["photos"]:
        assert ph["status"] == "ok" and ph["mirrored"] and not ph["neck_known"], ph
        assert sum(MIRRORED_NECK in w for w in ph["warnings"]) == 1
    for ph in right["photos"]:
        assert ph["status"] == "ok" and not ph["mirrored"] and ph["neck_known"]
        assert not any(MIRRORED_NECK in w for w in ph["warnings"])
