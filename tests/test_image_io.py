"""vpcalib.photos.image_io: every stage's one image reader.

Phone photos: HEIC (pillow-heif), WebP, the EXIF orientation (pixels stored
turned, Orientation = 6) and EXIF focal length; 16-bit, RGBA and grey files as
8-bit BGR; a file that cannot be read gives one line with the reason and its fix.
"""
import sys

import numpy as np
import pytest
from PIL import Image

from vpcalib.core.errors import InputError
from vpcalib.photos import image_io
from vpcalib.photos.image_io import exif_quarter_turns, list_images, read_image, try_read_image

#: EXIF tags: Orientation, the Exif IFD pointer, FocalLengthIn35mmFilm.
ORIENTATION, EXIF_IFD, FOCAL_35MM = 0x0112, 0x8769, 0xA405
#: Mean |difference| (of 255) a lossy encoding at quality 95 leaves on the smooth test image.
LOSSY_TOL = 3.0


def _upright_rgb(w=96, h=64) -> np.ndarray:
    """A smooth image (lossy codecs keep it well) whose every turn and flip differs: (h, w, 3) RGB."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([255 * x / (w - 1), 255 * y / (h - 1), 128 + 100 * np.sin(x / 9.0) * (y / h)],
                    -1).astype(np.uint8)


def _exif(orientation=None, focal_35mm=None) -> bytes:
    ex = Image.Exif()
    if orientation is not None:
        ex[ORIENTATION] = orientation
    if focal_35mm is not None:
        ex.get_ifd(EXIF_IFD)[FOCAL_35MM] = focal_35mm
    return ex.tobytes()


def _mean_abs(a, b) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.mean(np.abs(a.astype(int) - b.astype(int))))


def _gray(rgb) -> np.ndarray:
    import cv2

    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


@pytest.fixture
def heif():
    """Pillow writes HEIC (a dependency of vpcalib: missing, these tests fail rather than skip)."""
    import pillow_heif

    pillow_heif.register_heif_opener()
    return pillow_heif


def test_heic_read_back_equal_to_source(tmp_path, heif):
    src = _upright_rgb()
    p = tmp_path / "IMG_0001.HEIC"
    Image.fromarray(src).save(p, format="HEIF", quality=95)
    bgr = read_image(p)
    assert bgr.dtype == np.uint8 and bgr.shape == src.shape
    assert _mean_abs(bgr[:, :, ::-1], src) < LOSSY_TOL
    assert _mean_abs(read_image(p, "gray"), _gray(src)) < LOSSY_TOL


def test_heic_turned_photo_upright_and_its_focal_length_read(tmp_path, heif):
    from vpcalib.measure.intrinsics import exif_focal_35mm, photo_cameras

    src = _upright_rgb()
    p = tmp_path / "IMG_0002.heic"
    # an iPhone held upright: the pixels are stored turned, the file says to turn them back
    Image.fromarray(np.rot90(src, 1).copy()).save(p, format="HEIF", quality=95,
                                                  exif=_exif(orientation=6, focal_35mm=26))
    bgr = read_image(p)
    assert _mean_abs(bgr[:, :, ::-1], src) < LOSSY_TOL
    assert exif_focal_35mm(p) == 26.0
    (cam,), source = photo_cameras(p, (bgr.shape[1], bgr.shape[0]))
    assert source == "exif" and tuple(cam.image_size) == (src.shape[1], src.shape[0])


def test_heic_without_its_decoder_says_how_to_get_it(tmp_path, heif, monkeypatch):
    p = tmp_path / "IMG_0003.heic"
    Image.fromarray(_upright_rgb()).save(p, format="HEIF")
    monkeypatch.setitem(sys.modules, "pillow_heif", None)     # import pillow_heif: ImportError
    image_io._heif_opener.cache_clear()
    try:
        with pytest.raises(InputError) as e:
            read_image(p)
    finally:
        monkeypatch.undo()
        image_io._heif_opener.cache_clear()
    msg = str(e.value)
    assert "\n" not in msg and "HEIC" in msg and "pillow-heif" in msg and "pip install pillow-heif" in msg
    assert read_image(p).shape == (64, 96, 3)                   # with it back, it reads


@pytest.mark.parametrize("kind", ["rgba_png", "16bit_png", "16bit_gray_png", "gray_jpeg", "webp"])
def test_formats_read_as_bgr_uint8(tmp_path, kind):
    import cv2

    src = _upright_rgb()
    if kind == "rgba_png":
        p = tmp_path / "a.png"
        Image.fromarray(np.dstack([src, np.full(src.shape[:2], 40, np.uint8)]), "RGBA").save(p)
        want, tol = src, 0.0
    elif kind == "16bit_png":
        p = tmp_path / "a.png"
        cv2.imwrite(str(p), src[:, :, ::-1].astype(np.uint16) * 257)     # 8-bit values spread to 16 bits
        want, tol = src, 0.0
    elif kind == "16bit_gray_png":
        p = tmp_path / "a.png"
        Image.fromarray(_gray(src).astype(np.uint16) * 257).save(p)
        assert Image.open(p).mode.startswith("I;16")
        want, tol = np.repeat(_gray(src)[:, :, None], 3, axis=2), 0.0
    elif kind == "gray_jpeg":
        p = tmp_path / "a.jpg"
        Image.fromarray(_gray(src), "L").save(p, quality=95)
        want, tol = np.repeat(_gray(src)[:, :, None], 3, axis=2), LOSSY_TOL
    else:
        p = tmp_path / "a.webp"
        Image.fromarray(src).save(p, quality=95)
        want, tol = src, LOSSY_TOL
    bgr = read_image(p)
    assert bgr.dtype == np.uint8 and bgr.ndim == 3 and bgr.shape[2] == 3
    assert _mean_abs(bgr[:, :, ::-1], want) <= tol
    g = read_image(p, "gray")
    assert g.dtype == np.uint8 and g.shape == src.shape[:2]


@pytest.mark.parametrize("ext", ["jpg", "png", "webp", "tif"])
def test_orientation_6_read_upright(tmp_path, ext):
    from vpcalib.measure.intrinsics import photo_cameras

    src = _upright_rgb()
    p = tmp_path / f"turned.{ext}"
    Image.fromarray(np.rot90(src, 1).copy()).save(p, exif=_exif(orientation=6, focal_35mm=28),
                                                  **({"quality": 95} if ext in ("jpg", "webp") else {}))
    with Image.open(p) as im:
        # stored turned, the file says so: the test means something (Pillow's TIFF reader turns on opening)
        assert im.getexif().get(ORIENTATION) == 6
        assert ext == "tif" or im.size == (src.shape[0], src.shape[1])
    tol = LOSSY_TOL if ext in ("jpg", "webp") else 0.0
    bgr = read_image(p)
    assert _mean_abs(bgr[:, :, ::-1], src) <= tol
    assert _mean_abs(read_image(p, "gray"), _gray(src)) <= tol + 1.0     # +1: grey rounding of two decoders
    # the camera is built for the upright pixels: its image size and centre are theirs
    (cam,), source = photo_cameras(p, (bgr.shape[1], bgr.shape[0]))
    w, h = src.shape[1], src.shape[0]
    assert source == "exif" and tuple(cam.image_size) == (w, h)
    assert np.allclose([cam.cx, cam.cy], [(w - 1) / 2, (h - 1) / 2])


@pytest.mark.parametrize("ext", ["jpg", "heic"])
def test_photo_held_the_other_way_turns_the_calibration(tmp_path, ext, heif):
    # Calibrated held sideways (landscape), the chord photo held upright: its EXIF orientation 6
    # turns K with it (HEIC too: pillow-heif turns it as it opens it and keeps the camera's value
    # aside). Without the tag (an app that turned the pixels and dropped it) the turn's direction
    # is unknown: refused with the reason, not "a crop or another camera". A camera.json from
    # before vpcalib recorded its frame is not turned (it is in its upright photos' frame).
    from vpcalib.measure.intrinsics import photo_cameras
    from vpcalib.photos.camera import Camera

    src = _upright_rgb(64, 96)                                  # portrait as shown
    p = tmp_path / f"upright.{ext}"
    Image.fromarray(np.rot90(src, 1).copy()).save(p, exif=_exif(orientation=6), quality=95)
    img = read_image(p)
    assert img.shape[:2] == (96, 64) and exif_quarter_turns(p) == 1
    K = np.array([[2000.0, 0, 990.0], [0, 1990.0, 610.0], [0, 0, 1]])
    cam = Camera(K, np.zeros(5), (1920, 1280), {"exif_quarter_turns": 0})
    (turned,), source = photo_cameras(p, (img.shape[1], img.shape[0]), cam)
    s = 64 / 1280
    assert source == "camera.json" and turned.image_size == (64, 96)
    assert np.allclose([turned.fx, turned.fy], [1990.0 * s, 2000.0 * s])
    # one clockwise turn: cx' = H - 1 - cy, cy' = cx (then scaled with OpenCV's pixel centres)
    assert np.allclose([turned.cx, turned.cy], [(1279 - 610.0 + 0.5) * s - 0.5, (990.0 + 0.5) * s - 0.5])
    baked = tmp_path / "baked.jpg"
    Image.fromarray(src).save(baked, quality=95)
    for photo, camera in ((baked, cam), (p, Camera(K, np.zeros(5), (1920, 1280)))):
        with pytest.raises(InputError) as e:
            photo_cameras(photo, (64, 96), camera)
        assert "64x96" in str(e.value) and "turned" in str(e.value) and "hold the phone" in str(e.value)
    old = Camera(K, np.zeros(5), (1280, 1920))                 # old file, portrait board photos
    (same,), _ = photo_cameras(p, (64, 96), old)
    # scaled by 64 / 1280 with OpenCV's pixel centres, fx and fy not swapped
    assert np.allclose([same.fx, same.fy, same.cx, same.cy],
                       [2000.0 * s, 1990.0 * s, (990.0 + 0.5) * s - 0.5, (610.0 + 0.5) * s - 0.5])
    with pytest.raises(InputError, match="a crop or another camera"):   # another aspect: as before
        cam.scaled_to(64, 64)


def _damaged_jpeg(p):
    Image.fromarray(_upright_rgb()).save(p, quality=95)
    p.write_bytes(p.read_bytes()[:150])                         # cut inside its header


@pytest.mark.parametrize("case, reason, fix", [
    ("empty", "empty (0 bytes)", "copy the photo"),
    ("text", "not an image file (it holds text)", "give the photo itself, as JPEG"),
    ("damaged", "damaged or truncated JPEG", "copy the photo"),
    ("missing", "no such file", "check the path"),
])
def test_unreadable_file_one_line_reason_and_fix(tmp_path, case, reason, fix):
    p = tmp_path / "IMG_0004.jpg"
    if case == "empty":
        p.write_bytes(b"")
    elif case == "text":
        p.write_text("<html><body>Sign in to see this photo</body></html>\n")
    elif case == "damaged":
        _damaged_jpeg(p)
    with pytest.raises(InputError) as e:
        read_image(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{p}: unreadable image: ") and reason in msg
    assert f"(fix: {fix}" in msg
    img, why = try_read_image(p, "gray")
    assert img is None and why == msg[len(f"{p}: "):]


def test_unopenable_file_is_an_input_error(tmp_path, monkeypatch):
    import builtins

    p = tmp_path / "locked.jpg"
    Image.fromarray(_upright_rgb()).save(p)
    real_open = builtins.open

    def refuse(f, *a, **k):
        if str(f) == str(p):
            raise PermissionError(13, "Permission denied")
        return real_open(f, *a, **k)

    monkeypatch.setattr(builtins, "open", refuse)       # root reads any file: chmod cannot show it
    with pytest.raises(InputError, match="cannot be opened .Permission denied.*permissions"):
        read_image(p)


def test_bad_mode_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="mode"):
        read_image(tmp_path / "a.jpg", "rgb")


def test_list_images_lists_phone_formats(tmp_path):
    for name in ("IMG_1.HEIC", "IMG_2.heif", "c.webp", "d.JPG", "e.png", "notes.txt", "a.json", ".hidden.jpg"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in list_images(tmp_path)] == ["IMG_1.HEIC", "IMG_2.heif", "c.webp", "d.JPG", "e.png"]
    from vpcalib.photos.camera import list_images as former_place

    assert former_place is list_images


def test_folder_without_photos_names_the_endings_looked_for(tmp_path, capsys):
    from vpcalib.cli.main import main

    (tmp_path / "IMG_1.jxl").write_bytes(b"")      # JPEG XL: not read
    (tmp_path / "notes.txt").write_text("chords")
    rc = main(["measure", str(tmp_path), "--no-detect", "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "no photos (" in err and ".heic" in err and ".webp" in err


def _folder_with_an_empty_photo(d):
    import cv2

    d.mkdir(exist_ok=True)
    (d / "a_empty.jpg").write_bytes(b"")
    cv2.imwrite(str(d / "b_plain.png"), np.full((240, 320, 3), 90, np.uint8))   # no annotation
    return d


def test_measure_unreadable_photo_gets_one_message(tmp_path):
    from vpcalib.measure.folder import MeasureOptions, format_summary, measure_folder

    d = _folder_with_an_empty_photo(tmp_path)
    doc = measure_folder(d, None, MeasureOptions(landmarks="annotations"))
    by = {p["image"]: p for p in doc["photos"]}
    empty = by["a_empty.jpg"]
    assert empty["status"] == "failed" and "empty (0 bytes)" in empty["message"]
    assert empty["warnings"] == []                              # no "no chord label" after the reason
    assert any("no chord label" in w for w in by["b_plain.png"]["warnings"])   # the read one still has it
    lines = [ln for ln in format_summary(doc, "m.json").splitlines() if "a_empty.jpg" in ln]
    assert len(lines) == 1 and "FAILED" in lines[0] and "unreadable image" in lines[0]


def test_cli_measure_unreadable_photo_one_line_no_traceback(tmp_path, capsys):
    from vpcalib.cli.main import main

    d = _folder_with_an_empty_photo(tmp_path / "photos")
    rc = main(["measure", str(d), "--no-detect", "--out", str(tmp_path / "m.json"), "--quiet"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    # no photo measured: exit 2 with one line, the first failure (the empty photo) in it
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "a_empty.jpg: unreadable image: the file is empty (0 bytes)" in lines[0]
    assert not (tmp_path / "m.json").exists()


@pytest.mark.slow
def test_cli_measure_partial_run_lists_the_unreadable_photo_once(tmp_path, capsys):
    # One photo measured (an annotated synthetic hand), one empty: the partial exit, and the
    # summary names the empty photo on one FAILED line, with no label warning for it.
    import cv2

    from vpcalib.cli.main import main
    from vpcalib.core._jax import jnp
    from vpcalib.core.hand import forward_kinematics, hand_from_length
    from vpcalib.photos.camera import Camera, write_camera
    from vpcalib.photos.landmarks import write_coco

    w, h = 1280, 960
    k = np.array([[1100.0, 0.0, (w - 1) / 2], [0.0, 1100.0, (h - 1) / 2], [0.0, 0.0, 1.0]])
    lm = np.asarray(forward_kinematics(jnp.full((5, 4), 0.3), jnp.asarray([0.0, 0.0, 450.0, 0.1, 0.2, 0.1]),
                                       hand_from_length()))
    px = lm[:, :2] / lm[:, 2:] * k[0, 0] + k[:2, 2]
    d = _folder_with_an_empty_photo(tmp_path / "photos")
    (d / "b_plain.png").unlink()
    cv2.imwrite(str(d / "hand.png"), np.full((h, w, 3), 60, np.uint8))
    write_coco(d / "annotations.json", {"hand.png": (px, np.full(21, 2))})
    write_camera(tmp_path / "camera.json", Camera(k, np.zeros(5), (w, h)))
    rc = main(["measure", str(d), "--no-detect", "--camera", str(tmp_path / "camera.json"), "--hand", "left",
               "--fixed-hand", "--out", str(tmp_path / "m.json"), "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 3 and "Traceback" not in err, err                # EXIT_PARTIAL, as for any failed photo
    lines = [ln for ln in out.splitlines() if "a_empty.jpg" in ln]
    assert len(lines) == 1 and lines[0].strip().startswith("FAILED a_empty.jpg: unreadable image"), out


def test_truncated_jpeg_is_refused_not_half_read(tmp_path):
    """A JPEG cut in its image data (an interrupted copy): OpenCV alone decodes the top and fills the
    rest with grey, and the hand would be fitted to that; refused with the reason and the fix."""
    import cv2

    p = tmp_path / "IMG_0005.jpg"
    Image.fromarray(_upright_rgb(640, 480)).save(p, quality=95)
    whole = read_image(p)
    data = p.read_bytes()
    p.write_bytes(data[:len(data) // 2])
    assert cv2.imread(str(p)) is not None                      # what a plain reader does
    with pytest.raises(InputError, match="truncated .its end is missing.*copy the photo"):
        read_image(p)
    # data after the end marker (as some cameras append) is not a truncation
    p.write_bytes(data + b"\0" * 5000 + b"trailer")
    assert np.array_equal(read_image(p), whole)


def test_greyscale_photo_told_apart_from_a_colour_one(shared_dir):
    import cv2

    img = read_image(shared_dir / "data" / "real" / "guitar-photos" / "image102.jpg")
    assert not image_io.is_greyscale(img)
    grey = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    assert image_io.is_greyscale(grey) and image_io.is_greyscale(grey[:, :, 0])
    ok, enc = cv2.imencode(".jpg", grey, [cv2.IMWRITE_JPEG_QUALITY, 60])    # grey saved as colour JPEG
    assert image_io.is_greyscale(cv2.imdecode(enc, cv2.IMREAD_COLOR))
    faded = cv2.addWeighted(img, 0.25, grey, 0.75, 0)           # a quarter of the colour is still colour
    assert not image_io.is_greyscale(faded)


def test_measure_warns_of_a_greyscale_photo_only(tmp_path, shared_dir):
    import cv2

    from vpcalib.measure.folder import GREYSCALE_WARNING, MeasureOptions, measure_folder

    img = read_image(shared_dir / "data" / "real" / "guitar-photos" / "image102.jpg")
    cv2.imwrite(str(tmp_path / "colour.jpg"), img)
    cv2.imwrite(str(tmp_path / "grey.jpg"), cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    doc = measure_folder(tmp_path, None, MeasureOptions(landmarks="annotations"))
    by = {p["image"]: p for p in doc["photos"]}
    assert GREYSCALE_WARNING in by["grey.jpg"]["warnings"]
    assert GREYSCALE_WARNING not in by["colour.jpg"]["warnings"]


def test_raw_and_gif_files_are_named_not_skipped_silently(tmp_path, capsys):
    from vpcalib.cli.main import main

    (tmp_path / "IMG_0001.DNG").write_bytes(b"II*\x00raw")
    (tmp_path / "IMG_0002.dng").write_bytes(b"II*\x00raw")
    rc = main(["measure", str(tmp_path), "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    # only RAW files: the one-line error says why there is nothing to measure, and what to do
    assert rc == 2 and "2 RAW file(s) not read (IMG_0001.DNG, IMG_0002.dng): export them as JPEG" in err
    assert len(err.strip().splitlines()) == 1, err
    Image.fromarray(_upright_rgb()).save(tmp_path / "a.avif")
    Image.fromarray(_upright_rgb()).save(tmp_path / "b.gif")
    assert [p.name for p in list_images(tmp_path)] == ["a.avif"]        # AVIF is read (Pillow, OpenCV)
    assert read_image(tmp_path / "a.avif").shape == (64, 96, 3)
    assert image_io.unread_photos(tmp_path) == ("3 GIF and RAW file(s) not read (IMG_0001.DNG, IMG_0002.dng, "
                                                "b.gif): export them as JPEG (or PNG, HEIC) to measure them")


def test_truncated_jpeg_with_a_thumbnail_is_refused(tmp_path):
    """The end marker of an EXIF thumbnail (near the file's start) is not the image's end: a copy cut
    a little after the thumbnail is still refused."""
    import io

    big = Image.fromarray(np.repeat(np.repeat(_upright_rgb(), 8, axis=0), 8, axis=1))
    thumb = io.BytesIO()
    big.resize((160, 120)).save(thumb, "JPEG", quality=90)
    exif = Image.Exif()
    exif[0x0112] = 1
    p = tmp_path / "IMG_0006.jpg"
    big.save(p, quality=95, exif=exif.tobytes())
    data = p.read_bytes()
    # the thumbnail's bytes inside APP1 (as a camera writes it), then the cut
    app1_end = 4 + int.from_bytes(data[4:6], "big")
    withthumb = data[:app1_end] + b"\xff\xe2" + (len(thumb.getvalue()) + 2).to_bytes(2, "big") \
        + thumb.getvalue() + data[app1_end:]
    p.write_bytes(withthumb)
    assert read_image(p).shape == (512, 768, 3)
    p.write_bytes(withthumb[:app1_end + len(thumb.getvalue()) + 3000])
    with pytest.raises(InputError, match="truncated .its end is missing"):
        read_image(p)


def test_a_folder_whose_photos_are_in_a_subfolder_says_which(tmp_path, capsys):
    from vpcalib.cli.main import main

    (tmp_path / "session 1").mkdir()
    for n in ("a.jpg", "b.jpg"):
        Image.fromarray(_upright_rgb()).save(tmp_path / "session 1" / n)
    rc = main(["measure", str(tmp_path), "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "subfolder (session 1/ holds 2 photo(s)): give that folder" in err
