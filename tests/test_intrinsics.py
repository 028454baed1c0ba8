"""Camera calibration that knows when it does not know: a strongly distorting
lens, few views, the true K known (synthetic ChArUco photos)."""
import cv2
import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.photos.board import BoardSpec
from vpcalib.photos.camera import Camera, Pose, calibrate_charuco, read_camera
from vpcalib.photos.synth import RenderSettings, render_board_photo

SIZE = (640, 480)
#: Wide lens (about 80 deg across) with strong barrel distortion, k3 != 0.
STRONG = Camera(np.array([[380.0, 0.0, 330.0], [0.0, 380.0, 236.0], [0.0, 0.0, 1.0]]),
                np.array([-0.42, 0.22, 0.0, 0.0, -0.06]), SIZE)


def _pose(rng, spec, cam, fill, tilt_rad):
    """A board pose filling about ``fill`` of the image width, tilted up to ``tilt_rad``."""
    w, h = spec.size_mm
    c = np.array([w / 2, h / 2, 0.0])
    paper = np.array([[-10, -10, 0], [w + 10, -10, 0], [w + 10, h + 10, 0], [-10, h + 10, 0]], float)
    W, H = cam.image_size
    for _ in range(500):
        R = cv2.Rodrigues(np.array([rng.uniform(-tilt_rad, tilt_rad), rng.uniform(-tilt_rad, tilt_rad),
                                    rng.uniform(-0.3, 0.3)]))[0]
        D = cam.fx * w / (fill * W) * rng.uniform(0.9, 1.1)
        t = np.array([rng.uniform(-0.25, 0.25) * D * W / cam.fx, rng.uniform(-0.25, 0.25) * D * H / cam.fx, D])
        pose = Pose.from_Rt(R, t - R @ c)
        uv = cam.project(paper, pose)
        if np.all(uv > 5) and np.all(uv[:, 0] < W - 5) and np.all(uv[:, 1] < H - 5):
            return pose
    raise RuntimeError("no board pose in view")


def _views(folder, n, seed, fill, tilt_rad, cam=STRONG):
    spec = BoardSpec()
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n):
        img = render_board_photo(spec, _pose(rng, spec, cam, fill, tilt_rad), cam, RenderSettings(), rng)
        p = folder / f"board_{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return paths


def _rel(cam, name):
    return abs(getattr(cam, name) / getattr(STRONG, name) - 1.0)


def test_enough_views_pin_K_within_half_percent(tmp_path):
    res = calibrate_charuco(_views(tmp_path / "b", 12, 1, 0.6, 0.5), BoardSpec())
    cam = res.camera
    assert not res.refused and cam.info["pinned"]
    for name in ("fx", "fy"):
        assert _rel(cam, name) < 0.005, (name, getattr(cam, name))
    for name in ("cx", "cy"):
        assert _rel(cam, name) < 0.005, (name, getattr(cam, name))
    assert set(cam.info["std"]) >= {"fx", "fy", "cx", "cy", "k1", "k2", "k3"}
    assert cam.info["std"]["fx"] < 0.005 * cam.fx
    # k3 matters for this lens: the held-out error chooses the five-coefficient model
    assert cam.info["model"] == "k3"
    ho = {m: d["held_out_rms_px"] for m, d in cam.info["model_choice"]["models"].items()}
    assert ho["k3"] < ho["k3=0"]


@pytest.mark.parametrize("seed,fill,tilt", [(1, 0.6, 0.3), (2, 0.6, 0.3), (3, 0.5, 0.5),
                                            (1, 0.4, 0.08), (2, 0.4, 0.08)])
def test_four_views_strong_lens_within_1p5_percent_or_refused(tmp_path, seed, fill, tilt):
    res = calibrate_charuco(_views(tmp_path / "b", 4, seed, fill, tilt), BoardSpec())
    cam = res.camera
    good = max(_rel(cam, "fx"), _rel(cam, "fy")) < 0.015 and abs(cam.cx - STRONG.cx) < 0.015 * SIZE[0] \
        and abs(cam.cy - STRONG.cy) < 0.015 * SIZE[1]
    assert good or res.refused, f"wrong K reported as good: {cam.K.tolist()}"
    if res.refused:
        assert "more board views" in res.refused and cam.info["pinned"] is False
    if (fill, tilt) == (0.4, 0.08):
        # small near-frontal boards: focal length and distortion trade off (fx ~20 % off at an
        # RMS as low as the truth's); this must be refused
        assert res.refused and "fx uncertain" in res.refused


def test_cli_refuses_unpinned_camera_in_one_line(tmp_path, capsys):
    _views(tmp_path / "b", 4, 1, 0.4, 0.08)
    rc = main(["camera", str(tmp_path / "b"), "--board", "default", "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not (tmp_path / "c.json").exists()
    assert len(err) == 1 and "not pinned" in err[0] and "more board views" in err[0] and "Traceback" not in err[0]
    rc = main(["camera", str(tmp_path / "b"), "--board", "default", "--out", str(tmp_path / "c.json"),
               "--accept-unpinned"])
    assert rc == 0 and "WARNING" in capsys.readouterr().err
    cam = read_camera(tmp_path / "c.json")
    assert cam.info["pinned"] is False and cam.info["warning"]


def test_exif_focal_length_of_a_cropped_photo_is_not_used(tmp_path):
    """A photo whose EXIF says the camera wrote 640x480 but which is now 800x480 (padded) or
    300x300 (cropped): its 35 mm focal length describes another field of view, so the focal
    length is fitted instead and measure says why; the same photo resized to 320x240 keeps it."""
    from PIL import Image

    from vpcalib.measure.intrinsics import exif_cropped, photo_cameras

    ex = Image.Exif()
    ex.get_ifd(0x8769).update({0xA405: 35, 0xA002: 640, 0xA003: 480})
    cams = {}
    for name, size in (("resized", (320, 240)), ("padded", (800, 480)), ("cropped", (300, 300)),
                       ("turned", (480, 640))):
        p = tmp_path / f"{name}.jpg"
        Image.new("RGB", size, (90, 90, 90)).save(p, exif=ex.tobytes())
        cams[name] = photo_cameras(p, size, None)
    assert cams["resized"][1] == "exif" and cams["turned"][1] == "exif"
    assert cams["padded"][1] == cams["cropped"][1] == "fitted" and len(cams["padded"][0]) > 1
    why = exif_cropped(tmp_path / "padded.jpg", (800, 480))
    assert "640x480" in why and "800x480" in why and exif_cropped(tmp_path / "resized.jpg", (320, 240)) == ""
