"""Neck pose from ArUco neck markers and from marked fret/string points."""
import cv2
import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.chords import analyse, load_library, select
from vpcalib.core.energy import unpack
from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.player import default_player
from vpcalib.core.solve import initial_guess
from vpcalib.photos.camera import Pose, pose_error, write_camera
from vpcalib.photos.neck_pose import (
    NeckMarker,
    NeckMarkerLayout,
    image_to_string_fret,
    neck_point_mm,
    neck_pose_from_markers,
    neck_poses_for_photos,
    neck_to_string_fret,
    register_points,
)
from vpcalib.photos.synth import default_camera, render_synthetic_set


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("neck")
    # Hand poses from the core's initial guess (IK-aimed fingers): realistic
    # occlusion of the neck markers without compiling the minimiser.
    lib = select(load_library("builtin"), ["C", "G", "Am"])
    player, neck = default_player(), NeckGeometry()
    poses = [unpack(initial_guess(player.params, analyse(p, neck).targets, player.hand)) for p in lib]
    return render_synthetic_set(player, lib, d, seed=7, n_board_views=1, poses=poses)


def test_pose_from_markers_within_2mm_1deg(photos):
    cam = default_camera()
    for ph, path in zip(photos.truth["photos"], photos.chord_images):
        res = neck_pose_from_markers(cv2.imread(str(path)), cam)
        assert res.ok, res.message
        dt, dr = pose_error(res.pose, Pose.from_json(ph["pose"]))
        assert dt < 2.0 and dr < 1.0, (ph["chord"], dt, dr)
        assert res.rms_px < 1.0
        assert set(res.marker_ids) >= set(ph["neck_markers_visible"])


def test_misplaced_marker_rejected(photos):
    """A marker stuck 15 mm off its place is an outlier; the pose stays accurate."""
    cam = default_camera()
    good = NeckMarkerLayout.default()
    ms = list(good.markers)
    moved = ms[3].corners_mm + np.array([15.0, 0.0, 0.0])
    ms[3] = NeckMarker(ms[3].id, ms[3].side, ms[3].along_mm, moved)
    bad = NeckMarkerLayout(good.dictionary, good.marker_mm, tuple(ms))
    ph, path = photos.truth["photos"][0], photos.chord_images[0]
    res = neck_pose_from_markers(cv2.imread(str(path)), cam, bad)
    assert res.ok and ms[3].id not in res.marker_ids and "rejected" in res.message
    dt, dr = pose_error(res.pose, Pose.from_json(ph["pose"]))
    assert dt < 2.0 and dr < 1.0


def _marked_points(pose, cam, neck, rng, edge="bass", frets=range(0, 8), noise_px=1.0):
    pts = [{"kind": "fret_edge", "fret": n, "edge": edge} for n in frets]
    pts += [{"kind": "nut_string", "string": s} for s in range(1, 7)]
    P = np.array([neck_point_mm(p, neck) for p in pts])
    uv = cam.project(P, pose) + rng.normal(0.0, noise_px, (len(P), 2))
    for p, u in zip(pts, uv):
        p["xy_px"] = [float(u[0]), float(u[1])]
    return pts


@pytest.mark.parametrize("known_camera", [True, False])
def test_marked_points_map_fingertips_to_string_and_fret(photos, known_camera):
    """1 px noise on the marked points; fingertip contact patches (+-1.5 mm across
    the string, +-4 mm along it, around where a note is pressed) on strings 6..1,
    frets 1..5 map to the right (string, fret)."""
    cam, neck = default_camera(), NeckGeometry()
    rng = np.random.default_rng(3)
    n_bad, n = 0, 0
    for ph in photos.truth["photos"]:
        pose = Pose.from_json(ph["pose"])
        for trial in range(3):
            reg = register_points(_marked_points(pose, cam, neck, rng), neck, cam if known_camera else None,
                                  image_size=cam.image_size)
            for s in range(6):
                for fret in range(1, 6):
                    X = neck.target(s, fret) + np.array([rng.uniform(-4, 4), rng.uniform(-1.5, 1.5), 0.0])
                    sf = image_to_string_fret(cam.project(X[None], pose), reg, neck)[0]
                    n += 1
                    n_bad += (sf.string_index, sf.fret) != (s, fret) or not sf.on_board
    assert n_bad == 0, f"{n_bad} of {n} points mapped wrongly"


def test_marked_points_pose_with_camera(photos):
    cam, neck = default_camera(), NeckGeometry()
    rng = np.random.default_rng(5)
    pose = Pose.from_json(photos.truth["photos"][0]["pose"])
    pts = _marked_points(pose, cam, neck, rng, noise_px=0.0)
    pts += _marked_points(pose, cam, neck, rng, edge="treble", noise_px=0.0)[:8]
    reg = register_points(pts, neck, cam)
    dt, dr = pose_error(reg.pose, pose)
    assert dt < 0.5 and dr < 0.1 and reg.rms_px < 0.05


def test_a_fit_far_off_carries_the_misfit_reason_measure_retries_by():
    """register_points's refusal of a fit far above the marks' noise carries ``reason`` MISFIT;
    measure tries a photo's next candidate camera by that code (not by the message's
    wording), and the other refusals carry none."""
    from pathlib import Path

    from vpcalib.measure.folder import _neck_in_cameras
    from vpcalib.photos.camera import Camera
    from vpcalib.photos.neck_pose import MISFIT

    cam, neck = default_camera(), NeckGeometry()
    R, _ = cv2.Rodrigues(np.array([0.3, 0.5, 0.1]))
    pose = Pose(R, np.array([-150.0, 0.0, 450.0]))
    pts = _marked_points(pose, cam, neck, np.random.default_rng(5), noise_px=0.0)
    K = cam.K.copy()
    K[:2, :2] *= 0.1
    wrong = Camera(K, cam.dist, cam.image_size)           # a focal length 10x too short
    with pytest.raises(InputError, match="fit the neck geometry only to") as e:
        register_points(pts, neck, wrong)
    assert e.value.reason == MISFIT
    with pytest.raises(InputError, match="at least 4") as e:
        register_points(pts[:3], neck, wrong)
    assert e.value.reason == ""
    layout = NeckMarkerLayout.default(neck)
    res, j = _neck_in_cameras(Path("p.jpg"), None, [wrong, cam], layout, neck, {}, {"p.jpg": pts}, markers=False)
    assert res.ok and j == 1 and res.reason == ""
    res, j = _neck_in_cameras(Path("p.jpg"), None, [wrong], layout, neck, {}, {"p.jpg": pts}, markers=False)
    assert not res.ok and j == 0 and res.reason == MISFIT and "fit the neck geometry only to" in res.message


def test_string_fret_geometry():
    neck = NeckGeometry()
    for s in range(6):
        for fret in range(1, 13):
            x, y, _ = neck.target(s, fret)
            sf = neck_to_string_fret(x, y, neck)
            assert (sf.string_index, sf.string_number, sf.fret, sf.on_board) == (s, 6 - s, fret, True)
    assert not neck_to_string_fret(-3.0, 0.0, neck).on_board
    assert not neck_to_string_fret(100.0, 40.0, neck).on_board


def test_collinear_or_few_points_rejected():
    neck = NeckGeometry()
    pts = [{"kind": "fret_edge", "fret": n, "edge": "bass", "xy_px": [10.0 * n, 5.0]} for n in range(6)]
    with pytest.raises(InputError, match="one line"):
        register_points(pts, neck)
    with pytest.raises(InputError, match="at least 4"):
        register_points(pts[:3], neck)


def test_neck_photos_at_another_resolution_use_the_camera_scaled(tmp_path, photos):
    """camera --neck's poses (neck_poses_for_photos) on a photo saved at 0.6x its size: the
    calibration scaled to it (Camera.for_photo, as measure), the same pose as at full size; a
    photo of another aspect is refused with the reason. (It used to refuse any other size.)"""
    import cv2

    cam = default_camera()
    src = photos.chord_images[0]
    img = cv2.imread(str(src))
    h, w = img.shape[:2]
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(img, (round(0.6 * w), round(0.6 * h)), interpolation=cv2.INTER_AREA))
    squeezed = tmp_path / "squeezed.png"
    cv2.imwrite(str(squeezed), cv2.resize(img, (w, h // 2), interpolation=cv2.INTER_AREA))
    full, half, other = neck_poses_for_photos([src, small, squeezed], cam)
    assert full.ok and half.ok, half.message
    assert np.linalg.norm(np.subtract(half.pose.tvec_mm, full.pose.tvec_mm)) < 0.01 * np.linalg.norm(full.pose.tvec_mm)
    assert not other.ok and "aspect" in other.message


def test_bad_photos_one_message_each(tmp_path, photos, capsys):
    cam = default_camera()
    d = tmp_path / "mixed"
    d.mkdir()
    good = photos.chord_images[0]
    (d / good.name).write_bytes(good.read_bytes())
    (d / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (d / "board.png").write_bytes(photos.board_images[0].read_bytes())   # no neck markers
    res = neck_poses_for_photos(sorted(d.iterdir()), cam)
    by = {r.image.split("/")[-1]: r for r in res}
    assert by[good.name].ok and not by["broken.jpg"].ok and not by["board.png"].ok
    assert "unreadable" in by["broken.jpg"].message and "neck markers" in by["board.png"].message
    write_camera(tmp_path / "cam.json", cam)
    out = tmp_path / "neck.json"
    rc = main(["camera", str(d), "--neck", "--camera", str(tmp_path / "cam.json"), "--out", str(out),
               "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3 and out.exists() and len(err) == 2          # partial: two skipped, one each
    (d / good.name).unlink()
    rc = main(["camera", str(d), "--neck", "--camera", str(tmp_path / "cam.json"),
               "--out", str(tmp_path / "none.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 3 and "no neck pose" in err[-1]


def test_points_cli(tmp_path, photos, capsys):
    import json

    cam, neck = default_camera(), NeckGeometry()
    pose = Pose.from_json(photos.truth["photos"][0]["pose"])
    pts = _marked_points(pose, cam, neck, np.random.default_rng(1))
    doc = {"format": "vpcalib.neck_points", "version": 1,
           "photos": [{"image": "a.png", "points": pts}, {"image": "b.png", "points": pts[:2]}]}
    (tmp_path / "pts.json").write_text(json.dumps(doc))
    out = tmp_path / "reg.json"
    rc = main(["camera", "--points", str(tmp_path / "pts.json"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3 and len(err) == 1 and "b.png" in err[0] and "need at least 4" in err[0]   # partial
    reg = json.loads(out.read_text())
    assert [p["status"] for p in reg["photos"]] == ["ok", "failed"]
    H = np.array(reg["photos"][0]["homography_img_to_neck"])
    xy = cv2.perspectiveTransform(np.array([[pts[3]["xy_px"]]]), H).ravel()
    assert np.allclose(xy, neck_point_mm(pts[3], neck)[:2], atol=2.0)


def test_marked_photos_decode_each_photo_once(photos, monkeypatch):
    """register_marked_photos (camera --points) without a camera: a photo whose entry has no
    image_size is decoded once, for its size and the strings' refinement alike; one with a size,
    once for the refinement; without the refinement, only where the size is needed."""
    from vpcalib.photos import neck_file

    cam, neck = default_camera(), NeckGeometry()
    pose = Pose.from_json(photos.truth["photos"][0]["pose"])
    pts = _marked_points(pose, cam, neck, np.random.default_rng(1))
    path = photos.chord_images[0]
    decoded = []
    real_read = neck_file.try_read_image
    monkeypatch.setattr(neck_file, "try_read_image", lambda p, *a: decoded.append(p) or real_read(p, *a))
    sized = {"image": path.name, "points": pts, "image_size": list(cam.image_size)}
    for entry, refine, want in (({"image": path.name, "points": pts}, True, 1), (sized, True, 1),
                                ({"image": path.name, "points": pts}, False, 1), (sized, False, 0)):
        decoded.clear()
        doc = {"format": "vpcalib.neck_points", "version": 1, "photos": [entry]}
        rows = neck_file.register_marked_photos(doc, path.parent, neck, refine=refine)
        assert rows[0]["ok"] and rows[0]["image_size"] == list(cam.image_size)
        assert len(decoded) == want, (entry.keys(), refine, decoded)
