"""Refine a marked-points neck registration with the strings seen in the photo.

Marks on one fretboard edge and at the nut leave the strings at frets 2-5
extrapolated: a homography from two lines of points pins the perspective
across the board poorly. The strings themselves are visible as thin bright
lines: along each string's predicted image curve (from the first
registration), :func:`refine_with_strings` searches across it (within +-0.4
string spacings) for the strongest thin-line response (a white top-hat about
a third of a string spacing wide), keeps clear peaks only (3x the local
median: fingers and dark gaps give none), and refits the homography to those
string points together with the marks by RANSAC. The refit is kept only when
enough string points agree and the marks still fit within the registration's
refusal threshold.
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.photos.neck_pose import Registration, neck_mm_to_image_px, neck_point_mm

#: Fewest RANSAC-inlier string points for a refit to be kept.
MIN_STRING_POINTS = 8
#: A peak counts when its top-hat response is this many times the local median (+1).
PEAK_RATIO = 3.0


def _tophat(gray, width_px: float):
    import cv2

    k = max(3, int(round(width_px)) | 1)
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    return cv2.morphologyEx(gray, cv2.MORPH_TOPHAT, se).astype(np.float32)


def nut_spacing_px(reg: Registration, neck: NeckGeometry) -> float:
    """The strings' spacing at the nut in the photo, px (the outer strings' distance over 5),
    through the registration (and its lens distortion, where it has one)."""
    a = neck_mm_to_image_px(np.array([[0.0, float(neck.string_y(0, 0.0))],
                                      [0.0, float(neck.string_y(N_STRINGS - 1, 0.0))]]), reg)
    return float(np.linalg.norm(a[1] - a[0])) / (N_STRINGS - 1)


def string_points(image, reg: Registration, neck: NeckGeometry, n_frets: int, strings=None,
                  reach: float = 0.4) -> tuple:
    """String points found in the photo near their predicted curves, 4 samples per
    fret space from the nut to wire ``n_frets`` (at least 3). ``strings``: the string
    indices searched (0 = 6th string; default all six; -1 and 6 are where a string one
    spacing beyond the outer ones would lie); ``reach``: how far from its predicted curve a
    string is looked for, in string spacings.

    Returns
    -------
    (plane (M, 2) mm, image (M, 2) px, string spacing at the nut px: :func:`nut_spacing_px`)
    """
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image

    def proj(P):    # plane -> raw image, with the registration's lens distortion where it has one
        return neck_mm_to_image_px(np.asarray(P, float).reshape(-1, 2), reg)

    sp_px = nut_spacing_px(reg, neck)
    h, w = gray.shape
    offs = np.linspace(-reach, reach, 2 * int(round(20 * reach)) + 1)   # 0.025 spacings apart
    n = max(int(n_frets), 3)
    x_end_mm = float(neck.fret_x(n))
    xs = np.linspace(0.15 * x_end_mm / n, x_end_mm, 4 * n)
    # every candidate of every sample at once: (string, sample, offset) -> plane -> image
    S, X, O = np.meshgrid(np.arange(N_STRINGS) if strings is None else np.asarray(strings, float), xs, offs,
                          indexing="ij")
    sp = (neck.string_y(1, X) - neck.string_y(0, X))
    y0 = neck.string_y(S, X)
    cand = proj(np.stack([X, y0 + O * sp], -1).reshape(-1, 2)).reshape(S.shape + (2,))
    inside = np.all((cand >= 0) & (cand < [w - 1, h - 1]), axis=(-1, -2))
    src, dst = [], []
    if not inside.any():
        return np.zeros((0, 2)), np.zeros((0, 2)), sp_px
    # the thin-line response only over the candidates' bounding box (large photos)
    pad = int(sp_px) + 2
    c_in = cand[inside].reshape(-1, 2)
    x0, y0b = np.maximum(np.floor(c_in.min(0)).astype(int) - pad, 0)
    x1, y1 = np.minimum(np.ceil(c_in.max(0)).astype(int) + pad, [w - 1, h - 1])
    resp = _tophat(gray[y0b:y1 + 1, x0:x1 + 1], max(3.0, 0.35 * sp_px))
    iy = cand[..., 1].round().astype(int) - y0b
    ix = cand[..., 0].round().astype(int) - x0
    for k, j in zip(*np.nonzero(inside)):
        vals = resp[iy[k, j], ix[k, j]]
        m = int(np.argmax(vals))
        if 0 < m < len(offs) - 1 and vals[m] > PEAK_RATIO * (np.median(vals) + 1.0):
            src.append([xs[j], float(y0[k, j, 0])])
            dst.append(cand[k, j, m])
    return np.asarray(src, float).reshape(-1, 2), np.asarray(dst, float).reshape(-1, 2), sp_px


def refine_with_strings(image, reg: Registration, neck: NeckGeometry, points: list) -> Registration:
    """``reg`` refitted to the marks plus the strings found in ``image`` (see module doc),
    or ``reg`` itself when too few string points agree or the marks would fit worse than
    the refusal threshold. Known-camera (pose) registrations are returned unchanged.

    Parameters
    ----------
    image : ndarray (H, W[, 3]) uint8
    reg : Registration
        From :func:`vpcalib.photos.neck_pose.register_points` (use its
        ``extra["points"]``: the marks as renumbered).
    points : list of dict
        The marks.
    """
    import cv2

    if reg.pose is not None and not reg.extra.get("camera_estimated"):
        return reg
    frets = [int(p["fret"]) for p in points if p.get("kind") == "fret_edge"]
    src, dst, sp_px = string_points(image, reg, neck, max(frets + [3]))
    if len(src) < MIN_STRING_POINTS:
        return reg
    Q = np.array([neck_point_mm(p, neck)[:2] for p in points])
    P = np.array([p["xy_px"] for p in points], float)
    a = np.concatenate([src, Q])
    b = np.concatenate([dst, P])
    thr = max(1.5, 0.25 * sp_px)    # a quarter string spacing
    try:
        Hn, mask = cv2.findHomography(a, b, cv2.RANSAC, thr)
    except cv2.error:
        return reg
    if Hn is None or int(mask[: len(src)].sum()) < MIN_STRING_POINTS:
        return reg
    pr = cv2.perspectiveTransform(Q.reshape(-1, 1, 2), Hn).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((pr - P) ** 2, 1))))
    if not rms <= float(reg.extra.get("refuse_px", np.inf)):
        return reg
    H = np.linalg.inv(Hn)
    extra = dict(reg.extra, model=f"{reg.extra.get('model', 'homography')}+strings",
                 n_string_points=int(mask[: len(src)].sum()))
    return Registration(H / H[2, 2], None, None, rms, reg.n_points, extra)
