"""Each photo's camera: a calibration scaled to its size, its EXIF focal length, or a fitted one.

In order:

1. ``camera.json`` (``vpcalib camera``): turned by the quarter turns between the
   photo's EXIF orientation and the board photos' (a phone held the other way,
   :meth:`vpcalib.photos.camera.Camera.rotated`), then scaled to the photo's
   resolution (:meth:`vpcalib.photos.camera.Camera.scaled_to`; another aspect
   ratio is refused);
2. EXIF ``FocalLengthIn35mmFilm`` (:func:`vpcalib.photos.image_io.image_exif`: Pillow,
   with pillow-heif for HEIC; OpenCV does not read EXIF): ``f_px = f_35 *
   diagonal_px / 43.27`` (43.27 mm: the diagonal of a 36 x 24 mm frame),
   principal point at the image centre of the upright photo (the size
   :func:`~vpcalib.photos.image_io.read_image` gives, after the EXIF
   orientation), no distortion;
3. otherwise ``"fitted"``: :data:`FOCAL_CANDIDATES_35MM` focal lengths are all
   fitted (the middle one from scratch, the others from its optimum, see
   :func:`choose_cameras`), and the one with the lowest cost is kept. The
   focal length is weakly pinned by one hand (the known hand size gives the
   scale, the perspective of the hand the focal length), so it is reported,
   not trusted: it does not move the angles much, which are what is measured.

Source names: ``"camera.json"``, ``"exif"``, ``"fitted"`` (the photo's
``"intrinsics"`` in ``measurements.json``).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from vpcalib.core.energy import N_ANGLES
from vpcalib.measure.photo_fit import PhotoFit, fit_many
from vpcalib.photos.camera import Camera, aspect_tolerance
from vpcalib.photos.image_io import image_exif

#: Diagonal of the 35 mm film frame (36 x 24 mm), mm.
FILM_DIAGONAL_MM = 43.27
#: 35 mm-equivalent focal lengths tried where nothing is known (wide phone camera
#: to short tele).
FOCAL_CANDIDATES_35MM = (20.0, 28.0, 50.0)
#: The EXIF tag FocalLengthIn35mmFilm.
_FOCAL_35MM = 0xA405


#: The EXIF tags PixelXDimension, PixelYDimension: the image the camera wrote.
_PIXEL_X, _PIXEL_Y = 0xA002, 0xA003


def exif_cropped(path, image_size) -> str:
    """Why the photo's EXIF focal length no longer holds, or "": the camera wrote an image
    (EXIF PixelX/YDimension) of another aspect ratio than the photo now has (``image_size``,
    upright, either way round): cropped or padded since, so its field of view changed. (A
    resize keeps the aspect and the 35 mm-equivalent focal length; a crop that keeps the
    aspect cannot be told from one.)"""
    tags = image_exif(path)
    try:
        w0, h0 = int(tags.get(_PIXEL_X)), int(tags.get(_PIXEL_Y))
    except (TypeError, ValueError):
        return ""
    if w0 <= 0 or h0 <= 0:
        return ""
    w, h = int(image_size[0]), int(image_size[1])
    tol = aspect_tolerance((w0, h0), (w, h))
    if min(abs(w / h - w0 / h0), abs(w / h - h0 / w0)) <= tol * max(w / h, 1.0):
        return ""
    return (f"EXIF focal length not used: the camera wrote {w0}x{h0} px, the photo is {w}x{h} "
            "(cropped or padded since: another field of view); the focal length is fitted")


def exif_focal_35mm(path) -> float | None:
    """The photo's EXIF FocalLengthIn35mmFilm (mm; JPEG, HEIC, TIFF, WebP...), or None (none there)."""
    v = image_exif(path).get(_FOCAL_35MM)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if v > 0 else None


def camera_from_focal_35mm(focal_35mm: float, image_size) -> Camera:
    """A distortion-free camera of 35 mm-equivalent focal length, principal point at the centre."""
    w, h = int(image_size[0]), int(image_size[1])
    f = float(focal_35mm) * np.hypot(w, h) / FILM_DIAGONAL_MM
    k = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(k, np.zeros(5), (w, h), {"focal_35mm": float(focal_35mm)})


def photo_cameras(path, image_size, camera: Camera | None = None) -> tuple[list, str]:
    """The candidate cameras of one photo and where they come from.

    Parameters
    ----------
    path : path
        The photo (for its EXIF).
    image_size : (width_px, height_px)
    camera : Camera, optional
        A calibration (``--camera``).

    Returns
    -------
    (list of Camera, str)
        One camera for ``"camera.json"`` and ``"exif"``; the
        :data:`FOCAL_CANDIDATES_35MM` cameras for ``"fitted"`` (also where the EXIF
        focal length no longer holds: :func:`exif_cropped`).

    Raises
    ------
    InputError
        When ``camera`` has another aspect ratio than the photo.
    """
    if camera is not None:
        return [camera.for_photo(path, image_size)], "camera.json"
    f35 = exif_focal_35mm(Path(path))
    if f35 is not None and not exif_cropped(path, image_size):
        return [camera_from_focal_35mm(f35, image_size)], "exif"
    return [camera_from_focal_35mm(f, image_size) for f in FOCAL_CANDIDATES_35MM], "fitted"


def _depth_scaled(y: np.ndarray, p, ratio: float) -> np.ndarray:
    """Unknowns ``y`` (26,) with the wrist's depth along the (first) camera's axis times ``ratio``:
    with the focal length times ``ratio`` the hand then projects about the same."""
    y = np.array(y, float)
    r, t = p.first_view_pose()
    cam = r @ y[N_ANGLES:N_ANGLES + 3] + t
    cam[2] *= ratio
    y[N_ANGLES:N_ANGLES + 3] = r.T @ (cam - t)
    return y


def choose_cameras(inputs: list, candidates: list, hand, opts, full_grid: bool = False) -> list:
    """Per photo, the index of the candidate camera whose fit costs least ("fitted" intrinsics).

    The middle candidate is fitted in full (PnP starts, warm-up); every other candidate
    starts from that optimum with the wrist's depth scaled by the ratio of the focal
    lengths (the hand then projects about the same) and is fitted without the warm-up:
    about half the work of fitting every candidate from scratch (scripts/bench_real.py).
    A photo whose middle fit fails has its other candidates fitted from scratch.

    Parameters
    ----------
    inputs : list of PhotoInput
    candidates : list of list of CameraModel
        Per photo, its candidate cameras (one: nothing to choose).
    hand : HandGeometry
    opts : FitOptions
    full_grid : bool
        Fit every candidate from scratch (the former way; scripts/bench_real.py times both).

    Returns
    -------
    list of int
        Per photo, the chosen index (0 where nothing fitted or only one candidate).
    """
    chosen = [0] * len(inputs)
    todo = [k for k, cams in enumerate(candidates) if len(cams) > 1]
    if not todo:
        return chosen
    if full_grid:
        rows = [replace(inputs[k], camera=c) for k in todo for c in candidates[k]]
        owner = [(k, j) for k in todo for j in range(len(candidates[k]))]
        best = {}
        for (k, j), f in zip(owner, fit_many(rows, hand, rows[0].camera, opts, recheck=False)):
            if isinstance(f, PhotoFit) and (k not in best or f.cost < best[k][0]):
                best[k] = (float(f.cost), j)
        for k, (_, j) in best.items():
            chosen[k] = j
        return chosen
    mid = {k: len(candidates[k]) // 2 for k in todo}
    rows = [replace(inputs[k], camera=candidates[k][mid[k]]) for k in todo]
    best = {}
    warm_rows, warm_starts, warm_owner, cold_rows, cold_owner = [], [], [], [], []
    for k, f in zip(todo, fit_many(rows, hand, rows[0].camera, opts, recheck=False)):
        others = [j for j in range(len(candidates[k])) if j != mid[k]]
        if isinstance(f, PhotoFit):
            best[k] = (float(f.cost), mid[k])
            fm = float(np.asarray(candidates[k][mid[k]].k_matrix)[0, 0])
            for j in others:
                ratio = float(np.asarray(candidates[k][j].k_matrix)[0, 0]) / fm
                warm_rows.append(replace(inputs[k], camera=candidates[k][j]))
                warm_starts.append(_depth_scaled(f.y, inputs[k], ratio))
                warm_owner.append((k, j))
        else:
            for j in others:
                cold_rows.append(replace(inputs[k], camera=candidates[k][j]))
                cold_owner.append((k, j))
    done = []
    if warm_rows:
        done += zip(warm_owner, fit_many(warm_rows, hand, warm_rows[0].camera, opts, y_start=warm_starts,
                                         recheck=False, warmup=False))
    if cold_rows:
        done += zip(cold_owner, fit_many(cold_rows, hand, cold_rows[0].camera, opts, recheck=False))
    for (k, j), f in done:
        if isinstance(f, PhotoFit) and (k not in best or f.cost < best[k][0]):
            best[k] = (float(f.cost), j)
    for k, (_, j) in best.items():
        chosen[k] = j
    return chosen
