"""Camera model, board specs and ChArUco calibration on synthetic board photos."""
import re

import cv2
import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.errors import InputError
from vpcalib.photos.board import BoardSpec, parse_board
from vpcalib.photos.camera import Camera, calibrate_charuco, read_camera, write_camera, write_opencv_yaml
from vpcalib.photos.synth import RenderSettings, board_camera_pose, default_camera, render_board_photo

N_VIEWS = 10


@pytest.fixture(scope="module")
def board_photos(tmp_path_factory):
    """10 synthetic ChArUco photos from the known camera; their folder and truth."""
    d = tmp_path_factory.mktemp("boards")
    cam, spec = default_camera(), BoardSpec()
    rng = np.random.default_rng(11)
    paths = []
    for k in range(N_VIEWS):
        img = render_board_photo(spec, board_camera_pose(rng, spec, cam), cam, RenderSettings(), rng)
        p = d / f"board_{k:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    return d, paths, cam, spec


@pytest.fixture(scope="module")
def calibration(board_photos):
    _, paths, _, spec = board_photos
    return calibrate_charuco(paths, spec)


def test_charuco_intrinsics_within_1_percent(board_photos, calibration):
    _, _, true, _ = board_photos
    cam = calibration.camera
    assert cam is not None and not calibration.messages
    for name in ("fx", "fy", "cx", "cy"):
        rel = abs(getattr(cam, name) / getattr(true, name) - 1.0)
        assert rel < 0.01, f"{name}: {getattr(cam, name):.2f} vs true {getattr(true, name):.2f}"
    assert calibration.rms_px < 0.5
    assert all(v.ok and v.rms_px < 0.5 for v in calibration.views)
    # distortion recovered well enough to matter: reprojection of a far corner ray
    pts = np.array([[0.55, 0.4, 1.0], [-0.5, -0.4, 1.0]]) * 500.0
    assert np.abs(cam.project(pts) - true.project(pts)).max() < 1.0


def test_camera_json_and_yaml_roundtrip(tmp_path, calibration):
    cam = calibration.camera
    write_camera(tmp_path / "camera.json", cam)
    back = read_camera(tmp_path / "camera.json")
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist, cam.dist)
    assert back.image_size == cam.image_size and back.info["rms_px"] == pytest.approx(cam.info["rms_px"])
    write_opencv_yaml(tmp_path / "camera.yaml", cam)
    fs = cv2.FileStorage(str(tmp_path / "camera.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), cam.K)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel(), cam.dist)
    assert int(fs.getNode("image_width").real()) == cam.image_size[0]


def test_undistort_inverts_project():
    cam = default_camera()
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-250, 250, 50), rng.uniform(-200, 200, 50), np.full(50, 500.0)])
    ideal = pts[:, :2] / pts[:, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    np.testing.assert_allclose(cam.undistort_px(cam.project(pts)), ideal, atol=1e-3)


def test_board_spec_parsing(tmp_path):
    assert parse_board("default") == BoardSpec()
    s = parse_board("7x5:30:22:DICT_4X4_50:legacy")
    assert (s.squares_x, s.squares_y, s.square_mm, s.marker_mm, s.dictionary, s.legacy) == \
        (7, 5, 30.0, 22.0, "DICT_4X4_50", True)
    f = tmp_path / "b.json"
    f.write_text('{"squares_x": 5, "squares_y": 7, "square_mm": 20, "marker_mm": 15, '
                 '"dictionary": "DICT_6X6_250"}')
    assert parse_board(str(f)).dictionary == "DICT_6X6_250"
    for bad in ("9x6:25", "9x6:25:30:DICT_5X5_100", "9x6:25:18:DICT_NOPE", "nonsense"):
        with pytest.raises(InputError):
            parse_board(bad)
    f.write_text('{"squares_x": 5, "squares_y": 7, "square_mm": 20, "marker_mm": 25, '
                 '"dictionary": "DICT_6X6_250"}')
    with pytest.raises(InputError, match="marker_mm"):
        parse_board(str(f))


def test_bad_photos_dropped_with_one_message_each(tmp_path, board_photos, capsys):
    d, paths, _, _ = board_photos
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for p in paths[:6]:
        (mixed / p.name).write_bytes(p.read_bytes())
    (mixed / "broken.png").write_bytes(b"this is not an image")
    cv2.imwrite(str(mixed / "blank.png"), np.full((960, 1280, 3), 120, np.uint8))
    out = tmp_path / "camera.json"
    rc = main(["camera", str(mixed), "--board", "default", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0 and out.exists()
    assert len(err) == 2
    assert any("broken.png" in e and "unreadable" in e for e in err)
    assert any("blank.png" in e and "no ArUco markers" in e for e in err)
    cam = read_camera(out)
    assert len(cam.info["views"]) == 6
    assert {v["image"] for v in cam.info["dropped"]} == {"broken.png", "blank.png"}


def test_mismatched_board_spec_fails_clearly(tmp_path, board_photos, capsys):
    d, paths, _, _ = board_photos
    out = tmp_path / "camera.json"
    rc = main(["camera", str(d), "--board", "9x6:25:18:DICT_4X4_50", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not out.exists()
    assert len(err) == N_VIEWS + 1            # one line per photo, then the error
    assert "usable board views" in err[-1] and "Traceback" not in "".join(err)
    # right dictionary, wrong layout: markers are seen but the corners do not fit
    rc = main(["camera", str(d), "--board", "4x3:25:18:DICT_5X5_100", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and re.search(r"does not match|only \d+ ChArUco corners", err)


def test_printables_true_scale(tmp_path):
    from PIL import Image

    assert main(["board", "--out", str(tmp_path / "pdf"), "--dpi", "100"]) == 0
    pdf = (tmp_path / "pdf" / "charuco_board.pdf").read_bytes()
    box = [float(v) for v in re.search(rb"/MediaBox \[([^\]]*)\]", pdf).group(1).split()]
    w, h = BoardSpec().size_mm
    assert box[2] / 72 * 25.4 == pytest.approx(w + 20.0, abs=0.2)   # board + 10 mm margins
    assert main(["board", "--out", str(tmp_path / "png"), "--format", "png", "--dpi", "200"]) == 0
    im = Image.open(tmp_path / "png" / "charuco_board.png")
    assert im.info["dpi"][0] == pytest.approx(200, abs=0.5)
    assert im.size[0] == pytest.approx((w + 20.0) * 200 / 25.4, abs=1)
    strip = Image.open(tmp_path / "png" / "neck_strip_bass.png")
    assert strip.info["dpi"][0] == pytest.approx(200, abs=0.5)
    # the printed strip detects as the layout's bass markers
    g = np.asarray(strip.convert("L"))
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    ids = det.detectMarkers(g)[1]
    from vpcalib.photos.neck_pose import NeckMarkerLayout

    bass = {m.id for m in NeckMarkerLayout.default().markers if m.side == "bass"}
    assert set(ids.ravel().tolist()) == bass


def test_camera_rejects_bad_K():
    with pytest.raises(ValueError):
        Camera(np.eye(2), np.zeros(5), (10, 10))


def test_board_views_at_640x480():
    # The same field of view at half the pixels: the board is placed in frame for
    # every view of several sets (it used to be too close, so placing it raised),
    # and the views are the 1280x960 ones, scaled.
    spec = BoardSpec()
    small, big = default_camera((640, 480)), default_camera()
    paper = np.array([[0, 0, 0], [spec.size_mm[0], 0, 0], [spec.size_mm[0], spec.size_mm[1], 0],
                      [0, spec.size_mm[1], 0]], float)
    for seed in range(5):
        r_small, r_big = np.random.default_rng(seed), np.random.default_rng(seed)
        for _ in range(12):
            p_small, p_big = board_camera_pose(r_small, spec, small), board_camera_pose(r_big, spec, big)
            uv = small.project(paper, p_small)
            assert np.all((uv >= 0) & (uv < [640, 480]))
            np.testing.assert_allclose(p_small.tvec_mm, p_big.tvec_mm, rtol=1e-9)


def test_scaled_to_same_aspect_and_refuses_other():
    # Halving the resolution of a calibrated camera: a point projects to the
    # same place of the resized image (pixel centres: (u + 0.5) s - 0.5).
    cam = Camera(np.array([[800.0, 0, 319.5], [0, 810.0, 239.5], [0, 0, 1]]), np.array([-0.1, 0.02, 0, 0, 0]),
                 (640, 480))
    half = cam.scaled_to(320, 240)
    assert half.image_size == (320, 240) and half.fx == pytest.approx(400.0) and half.fy == pytest.approx(405.0)
    pts = np.array([[10.0, -20.0, 400.0], [-50.0, 30.0, 600.0]])
    np.testing.assert_allclose(half.project(pts), (cam.project(pts) + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert cam.scaled_to(640, 480) is cam
    with pytest.raises(InputError, match="aspect"):
        cam.scaled_to(640, 640)
    # the JAX form projects like OpenCV
    from vpcalib.core._jax import jnp
    from vpcalib.photos.camera_model import CameraModel, project_px

    np.testing.assert_allclose(np.asarray(project_px(jnp.asarray(pts), CameraModel.from_camera(half))),
                               half.project(pts), atol=1e-6)


def test_camera_turned_a_quarter_projects_the_turned_image():
    """A phone held the other way: the camera turned k quarter turns clockwise projects the turned
    scene to the turned pixels, distortion included (one turn maps (u, v) to (H - 1 - v, u))."""
    from vpcalib.photos.camera import Camera

    cam = Camera(np.array([[1500.0, 0, 2010.3], [0, 1490.0, 1498.7], [0, 0, 1]]),
                 np.array([0.1, -0.05, 0.003, -0.002, 0.01]), (4032, 3024))
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-300, 300, (50, 2)), rng.uniform(400, 900, 50)]
    uv = cam.project(pts)
    for k in (1, 2, 3):
        q, u, (w, h) = pts.copy(), uv.copy(), cam.image_size
        for _ in range(k):
            q = np.c_[-q[:, 1], q[:, 0], q[:, 2]]
            u = np.c_[h - 1 - u[:, 1], u[:, 0]]
            w, h = h, w
        turned = cam.rotated(k)
        assert turned.image_size == (w, h) and turned.info["exif_quarter_turns"] == k
        assert np.abs(turned.project(q) - u).max() < 1e-9
    assert cam.rotated(4) is cam
    assert np.allclose(cam.rotated(1).rotated(3).K, cam.K) and np.allclose(cam.rotated(2).rotated(2).dist, cam.dist)
    skewed = Camera(np.array([[1500.0, 3.0, 2000], [0, 1500.0, 1500], [0, 0, 1]]), np.zeros(5), (4032, 3024))
    with pytest.raises(InputError):
        skewed.rotated(1)


def test_board_photos_held_either_way_calibrate_one_camera(tmp_path, board_photos, calibration):
    """A phone's board photos, some held upright (stored as the sensor sees them, EXIF orientation
    6): each is turned back into the first photo's frame, and K is the same camera. With the first
    photo upright, K is in the upright frame, and measure turns it back for a landscape photo."""
    from PIL import Image

    from vpcalib.measure.intrinsics import photo_cameras

    _, paths, _, spec = board_photos
    ex = Image.Exif()
    ex[0x0112] = 6
    plain, mixed = [], []
    for k, p in enumerate(paths):
        rgb = Image.open(p).convert("RGB")
        plain.append(tmp_path / f"plain_{k:02d}.jpg")
        rgb.save(plain[-1], quality=95)
        mixed.append(tmp_path / f"mixed_{k:02d}.jpg")
        rgb.save(mixed[-1], quality=95, **({"exif": ex.tobytes()} if k % 2 == 0 else {}))
    a, b = calibrate_charuco(plain, spec), calibrate_charuco(mixed, spec)
    assert all(v.ok for v in b.views) and len(b.views) == N_VIEWS
    w, h = a.camera.image_size
    assert a.camera.info["exif_quarter_turns"] == 0 and b.camera.info["exif_quarter_turns"] == 1
    assert b.camera.image_size == (h, w)
    # the same to the corner finder's sub-pixel differences in the turned frame (0.04 px; a wrong
    # turn moves the principal point by ~170 px)
    back = b.camera.rotated(3)
    assert np.allclose(back.K, a.camera.K, rtol=1e-4) and np.allclose(back.dist, a.camera.dist, atol=2e-3)
    (cam,), _ = photo_cameras(plain[1], (w, h), b.camera)          # a landscape photo, no tag
    assert np.allclose(cam.K, a.camera.K, rtol=1e-4)
