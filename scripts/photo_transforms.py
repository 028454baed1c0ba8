"""Photo transforms for metamorphic benchmarks: the same photo as another camera or user gives it.

Each :class:`PhotoTransform` maps an image (H, W, 3 uint8 BGR) to its copy and points in the
original (OpenCV (x, y) px, pixel centres at integers; NaN rows stay NaN) to the same points in
the copy, so annotations made on the original can be checked on the copy. The geometric ones
follow OpenCV's pixel-centre convention exactly (``cv2.resize``: ``x' = (x + 0.5) s - 0.5``).

Used by ``scripts/measure_transforms.py``, ``scripts/neck_transforms.py`` and
``tests/test_neck_transforms.py``; import with ``scripts/`` on ``sys.path``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

#: Quality of the JPEG a transformed copy is written as (not the ``jpeg60`` transform's own).
WRITE_QUALITY = 95
#: Long side (px) of the ``up4000`` copy: a phone photo's resolution.
PHONE_LONG_PX = 4000
#: Grey of the ``pad15`` border, and its width as a fraction of each side.
PAD_GREY, PAD_FRAC = 128, 0.15
#: The fraction of each side the ``crop8`` copy cuts off (its points may then lie outside).
CROP_FRAC = 0.08


@dataclass(frozen=True)
class PhotoTransform:
    """``image(img) -> copy``; ``points(xy, size) -> xy in the copy`` (``size`` = (w, h) of the original)."""

    name: str
    description: str
    image: Callable[[np.ndarray], np.ndarray]
    points: Callable[[np.ndarray, tuple], np.ndarray]


def _same(xy, size):
    return np.asarray(xy, float).copy()


def _resize(s_of: Callable[[tuple], float], interp_up=cv2.INTER_CUBIC, interp_down=cv2.INTER_AREA):
    def image(img):
        h, w = img.shape[:2]
        s = s_of((w, h))
        size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
        return cv2.resize(img, size, interpolation=interp_up if s > 1 else interp_down)

    def points(xy, size):
        w, h = size
        s = s_of((w, h))
        # the exact per-axis scale of the rounded output size
        sx, sy = max(1, int(round(w * s))) / w, max(1, int(round(h * s))) / h
        xy = np.asarray(xy, float)
        return np.stack([(xy[:, 0] + 0.5) * sx - 0.5, (xy[:, 1] + 0.5) * sy - 0.5], axis=1)

    return image, points


def _rot90cw_points(xy, size):
    w, h = size
    xy = np.asarray(xy, float)
    return np.stack([h - 1 - xy[:, 1], xy[:, 0]], axis=1)


def _rot180_points(xy, size):
    w, h = size
    xy = np.asarray(xy, float)
    return np.stack([w - 1 - xy[:, 0], h - 1 - xy[:, 1]], axis=1)


def _jpeg(quality: int):
    def image(img):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("cv2.imencode failed")
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)

    return image


def _gamma(g: float):
    lut = np.clip(np.round(255.0 * (np.arange(256) / 255.0) ** (1.0 / g)), 0, 255).astype(np.uint8)
    return lambda img: lut[img]


def _crop_px(size):
    w, h = size
    return int(round(CROP_FRAC * w)), int(round(CROP_FRAC * h))


def _crop_image(img):
    h, w = img.shape[:2]
    x0, y0 = _crop_px((w, h))
    return img[y0:h - y0, x0:w - x0].copy()


def _crop_points(xy, size):
    return np.asarray(xy, float) - np.array(_crop_px(size), float)


def _pad_px(size):
    w, h = size
    return int(round(PAD_FRAC * w)), int(round(PAD_FRAC * h))


def _pad_image(img):
    h, w = img.shape[:2]
    px, py = _pad_px((w, h))
    return cv2.copyMakeBorder(img, py, py, px, px, cv2.BORDER_CONSTANT, value=(PAD_GREY,) * 3)


def _pad_points(xy, size):
    px, py = _pad_px(size)
    return np.asarray(xy, float) + np.array([px, py], float)


_up_img, _up_pts = _resize(lambda size: PHONE_LONG_PX / max(size))
_down_img, _down_pts = _resize(lambda size: 0.5)

TRANSFORMS: dict[str, PhotoTransform] = {t.name: t for t in (
    PhotoTransform("identity", "the photo as it is (file copied)", lambda img: img, _same),
    PhotoTransform("up4000", f"upscaled (bicubic) to a long side of {PHONE_LONG_PX} px", _up_img, _up_pts),
    PhotoTransform("down0.5", "downscaled x0.5 (area)", _down_img, _down_pts),
    PhotoTransform("rot90cw", "rotated 90 degrees clockwise (portrait, no EXIF tag)",
                   lambda img: cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE), _rot90cw_points),
    PhotoTransform("rot180", "rotated 180 degrees", lambda img: cv2.rotate(img, cv2.ROTATE_180), _rot180_points),
    PhotoTransform("dark0.5", "darkened x0.5", lambda img: (img.astype(np.float32) * 0.5).round().astype(np.uint8),
                   _same),
    PhotoTransform("jpeg60", "re-saved as JPEG quality 60", _jpeg(60), _same),
    PhotoTransform("pad15", f"a grey border {100 * PAD_FRAC:g} % of each side wide (the hand smaller)",
                   _pad_image, _pad_points),
    PhotoTransform("jpeg70", "re-saved as JPEG quality 70", _jpeg(70), _same),
    PhotoTransform("gamma1.6", "gamma 1.6 (brighter mid-tones)", _gamma(1.6), _same),
    PhotoTransform("crop8", f"{100 * CROP_FRAC:g} % cut off each side", _crop_image, _crop_points),
)}
#: The transforms ``scripts/measure_transforms.py`` runs by default.
MEASURE_SET = ("identity", "up4000", "down0.5", "rot90cw", "rot180", "dark0.5", "jpeg60", "pad15")
#: ... and ``scripts/neck_transforms.py``.
NECK_SET = ("identity", "rot180", "rot90cw", "dark0.5", "gamma1.6", "up4000", "down0.5", "jpeg70", "crop8")


def transform_xy(t: PhotoTransform, xy, size) -> np.ndarray:
    """Points ``xy`` (N, 2; NaN rows kept NaN) of an image of ``size`` = (w, h) in ``t``'s copy."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    out = np.full_like(xy, np.nan)
    ok = np.all(np.isfinite(xy), axis=1)
    if ok.any():
        out[ok] = t.points(xy[ok], size)
    return out
