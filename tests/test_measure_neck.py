"""vpcalib measure's neck source: a neck.json entry, else ArUco strips, else the
photo's marked frets and strings (CSV layout) registered with the camera; and
the fitted hand's press point (the pad, not the tip end)."""
import json

import cv2
import numpy as np

from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.folder import _neck_for
from vpcalib.measure.press import pad_point_mm
from vpcalib.photos.camera import look_at, pose_error
from vpcalib.photos.neck_file import read_neck_file
from vpcalib.photos.neck_pose import NeckMarkerLayout, Registration, image_to_string_fret, neck_point_mm
from vpcalib.photos.synth import default_camera


def _scene(tmp_path, noise_px=0.5):
    cam, neck = default_camera((640, 480)), NeckGeometry()
    pose = look_at([60.0, -180.0, 420.0], [60.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    rng = np.random.default_rng(2)
    frets = [{"kind": "fret_edge", "fret": n, "edge": "bass"} for n in range(1, 7)]
    strings = [{"kind": "nut_string", "string": s} for s in range(6, 0, -1)]
    uv_f = cam.project(np.array([neck_point_mm(p, neck) for p in frets]), pose)
    uv_s = cam.project(np.array([neck_point_mm(p, neck) for p in strings]), pose)
    uv_f += rng.normal(0, noise_px, uv_f.shape)
    uv_s += rng.normal(0, noise_px, uv_s.shape)
    img = np.full((480, 640, 3), 128, np.uint8)          # no ArUco strips in view
    cv2.imwrite(str(tmp_path / "shot.png"), img)
    np.savetxt(tmp_path / "shot_frets.csv", uv_f, delimiter=",", fmt="%.3f")
    np.savetxt(tmp_path / "shot_strings.csv", uv_s, delimiter=",", fmt="%.3f")
    return cam, neck, pose, img


def test_measure_falls_back_to_marked_points(tmp_path):
    cam, neck, pose, img = _scene(tmp_path)
    res = _neck_for(tmp_path / "shot.png", img, cam, NeckMarkerLayout.default(neck), neck, {})
    assert res.ok and res.method == "points", res.message
    dt, dr = pose_error(res.pose, pose)
    assert dt < 5.0 and dr < 3.0, (dt, dr)     # two marked lines pin the tilt loosely ...
    reg = Registration(np.eye(3), cam, res.pose, res.rms_px, 12, {"plane_z_mm": 0.0})
    for s in range(6):                          # ... but every press target maps to its cell
        for fret in range(1, 6):
            sf = image_to_string_fret(cam.project(neck.target(s, fret)[None], pose), reg, neck)[0]
            assert (sf.string_index, sf.fret) == (s, fret)



def test_marked_points_registered_again_without_the_photo(tmp_path):
    # measure registers a marked neck again in the focal length it chose without reading the
    # photo or searching it for markers (they were not found before): the same pose as with it
    cam, neck, pose, img = _scene(tmp_path)
    layout = NeckMarkerLayout.default(neck)
    with_img = _neck_for(tmp_path / "shot.png", img, cam, layout, neck, {})
    without = _neck_for(tmp_path / "shot.png", None, cam, layout, neck, {}, markers=False)
    assert without.ok and without.method == "points", without.message
    np.testing.assert_allclose(without.pose.tvec_mm, with_img.pose.tvec_mm, atol=1e-9)
    np.testing.assert_allclose(without.pose.R, with_img.pose.R, atol=1e-12)

def test_measure_reads_neck_json(tmp_path):
    cam, neck, pose, img = _scene(tmp_path)
    doc = {"format": "vpcalib.neck_points", "version": 1,
           "photos": [{"image": "shot.png", "status": "ok", "method": "points", "pose": pose.to_json(),
                       "rms_px": 0.4},
                      {"image": "other.png", "status": "failed", "method": "points", "message": "refused"}]}
    (tmp_path / "neck.json").write_text(json.dumps(doc))
    given = read_neck_file(str(tmp_path / "neck.json"), cam)
    assert given["shot.png"].ok and not given["other.png"].ok
    res = _neck_for(tmp_path / "shot.png", img, cam, NeckMarkerLayout.default(neck), neck, given)
    assert pose_error(res.pose, pose)[0] < 1e-6


def test_pad_point_is_back_from_the_tip_towards_the_dip():
    tip, dip = np.array([10.0, 0.0, 5.0]), np.array([10.0, 20.0, 25.0])
    pad = pad_point_mm(tip, dip, 3.0)
    assert np.isclose(np.linalg.norm(pad - tip), 3.0) and np.dot(pad - tip, dip - tip) > 0
