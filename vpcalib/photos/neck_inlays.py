"""Position-marker inlays (dots at frets 3 5 7 9, two at 12) between the fret wires: a
cue that numbers the wires without the nut (used by
:func:`vpcalib.photos.neck_detect._number_by_dots` where ``neck_detect.DOTS`` is on; off
by default: on the 60 real photos it numbers none more, docs/neck.md).

The wires' spacing pattern is self-similar: it fixes the fret numbers only up to a
shift, and without a seen nut the shift is unknown. The inlays are not self-similar:
in the fret spaces 1..11 (space n between wire n-1 and wire n) dots sit in spaces 3, 5,
7 and 9 only. :func:`space_dots` finds the dots: each fret space resampled to a patch
(:func:`space_patches`: the strings horizontal, a round dot stays round) and OpenCV's
``SimpleBlobDetector`` (round, convex, sized to the space, centred in it; light or dark);
:func:`dot_shifts` then scores each shift of the relative numbers by the dots that land on
dot spaces less those that do not.

Positions: ``u`` along the strings (unit vector ``e``), ``w`` across them (``n``), image px.
"""
from __future__ import annotations

import math

import numpy as np

#: Spaces with inlays (space n: between wire n-1 and wire n; two dots at 12, found as
#: one: the dots' row is searched across the board).
DOT_SPACES = (3, 5, 7, 9, 12, 15, 17, 19, 21)
IGNORED_SPACES = (24,)
#: Each fret space resampled to this many px along its middle :data:`PATCH_ALONG` of its
#: length (at most :data:`MAX_ROWS` rows across).
PATCH_PX = 40
PATCH_ALONG = 0.8
MAX_ROWS = 200
#: A dot: its diameter this fraction of the space's length (6 mm dots; spaces 18-36 mm),
#: its centre within :data:`DOT_CENTRE` of the space's middle.
DOT_DIAM = (0.12, 0.4)
DOT_CENTRE = 0.12
#: ... and round and convex (cv2.SimpleBlobDetector's filters).
MIN_CIRCULARITY = 0.75
MIN_CONVEXITY = 0.9
#: The reference in the same rows: from this to this fraction of the space from its middle
#: (the wires at 0.5 left out).
FLANK = (0.27, 0.42)
#: A space holds a dot where its contrast (gray levels) is at least this many times the
#: lower quartile of |contrast| over the spaces seen, and at least :data:`DOT_MIN_GRAY`.
DOT_Z = 3.0
DOT_MIN_GRAY = 12.0
#: The best shift's score at least, and the shifts within this of it kept for the checks.
MIN_SCORE = 2
SCORE_SLACK = 0


def space_patches(gray, e, nrm, band, tilt_rad: float, u_edges) -> list:
    """Each fret space between consecutive wire positions ``u_edges`` (K,) px (at the band's
    centre line) resampled to a patch :data:`PATCH_PX` per space length along the neck and
    at the same px scale across the band (so a round dot stays round): a list of K-1
    ``(rows, PATCH_PX) float32`` arrays (None where the space leaves the photo), the wires
    along ``tilt_rad`` (from square across the strings), the space's middle
    :data:`PATCH_ALONG` of its length kept (the wires left out)."""
    import cv2

    u_edges = np.asarray(u_edges, float)
    w0, w1 = band
    wc = 0.5 * (w0 + w1)
    t = math.tan(tilt_rad)
    g32 = gray.astype(np.float32)
    out = []
    for a, b in zip(u_edges[:-1], u_edges[1:]):
        sp = abs(float(b - a))
        if sp < 6:
            out.append(None)
            continue
        s = np.linspace(-PATCH_ALONG / 2, PATCH_ALONG / 2, PATCH_PX)
        step = PATCH_ALONG * sp / PATCH_PX
        ww = np.arange(w0, w1 + 1e-9, step)[:MAX_ROWS]
        U = (0.5 * (a + b) + s * (b - a))[None, :] + (ww[:, None] - wc) * t
        X = U[..., None] * e + ww[:, None, None] * nrm
        R = cv2.remap(g32, X[..., 0].astype(np.float32), X[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                      borderValue=-1.0)
        out.append(None if (R < 0).mean() > 0.05 else np.clip(R, 0, 255))
    return out


def space_dots(gray, e, nrm, band, tilt_rad: float, u_edges) -> tuple:
    """Inlay dots in each fret space (:func:`space_patches`), by OpenCV's
    ``SimpleBlobDetector`` (round, convex blobs :data:`DOT_DIAM` of the space across, their
    centre within :data:`DOT_CENTRE` of the space's middle along the neck): ``(dots (K-1,)
    int: +1 a light dot, -1 a dark one, 0 none; seen (K-1,) bool)``."""
    import cv2

    patches = space_patches(gray, e, nrm, band, tilt_rad, u_edges)
    p = cv2.SimpleBlobDetector_Params()
    p.filterByArea = True
    r0, r1 = (0.5 * d * PATCH_PX / PATCH_ALONG for d in DOT_DIAM)
    p.minArea, p.maxArea = math.pi * r0 ** 2, math.pi * r1 ** 2
    p.filterByCircularity, p.minCircularity = True, MIN_CIRCULARITY
    p.filterByConvexity, p.minConvexity = True, MIN_CONVEXITY
    p.filterByInertia, p.minInertiaRatio = True, 0.5
    p.minDistBetweenBlobs = 2.0
    det = {}
    for colour in (255, 0):
        p.filterByColor, p.blobColor = True, colour
        det[colour] = cv2.SimpleBlobDetector_create(p)
    dots = np.zeros(len(patches), int)
    seen = np.array([q is not None for q in patches])
    for i, q in enumerate(patches):
        if q is None:
            continue
        # the strings cross the dots: thin lines, removed by a median over 5 px
        img = cv2.medianBlur(q.astype(np.uint8), 5)
        found = []
        for colour, sign in ((255, 1), (0, -1)):
            for kp in det[colour].detect(img):
                if abs(kp.pt[0] - 0.5 * PATCH_PX) <= DOT_CENTRE * PATCH_PX / PATCH_ALONG:
                    found.append(sign)
        if found and len(set(found)) == 1:
            dots[i] = found[0]
    return dots, seen


def dot_shifts(dots, seen, first_label: int, shifts) -> list:
    """The shifts the dots favour. ``dots`` (K,) int (+1 light dot, -1 dark, 0 none),
    ``seen`` (K,) bool: consecutive fret spaces, the first labelled ``first_label`` when
    the shift is 0; ``shifts``: the shifts to try (space k then labelled
    ``first_label + k + shift``; labels under 1, beyond the nut, are not scored). For
    each polarity with at least two dots, a shift scores the dots on dot spaces
    (:data:`DOT_SPACES`) less the dots elsewhere; a dot beyond the nut rules it out.
    Returns [(shift, polarity, score)] of the shifts with the best score, which must be at
    least :data:`MIN_SCORE` and have no dot off the dot spaces (else [])."""
    d = np.asarray(dots, int)
    seen = np.asarray(seen, bool)
    out = []
    for pol in (1, -1):
        dot = seen & (d == pol)
        if dot.sum() < 2:
            continue
        for sh in shifts:
            lab = first_label + np.arange(len(d)) + sh
            scored = lab >= 1
            if (dot & ~scored).any():           # a dot beyond the nut: the headstock
                continue
            on = np.isin(lab, DOT_SPACES) & scored
            off = ~np.isin(lab, DOT_SPACES) & ~np.isin(lab, IGNORED_SPACES) & scored
            bad = int((dot & off).sum())
            out.append((int(sh), pol, int((dot & on).sum()) - bad, bad))
    if not out:
        return []
    best = max(o[2] for o in out)
    if best < MIN_SCORE:
        return []
    return [o[:3] for o in out if o[2] >= best - SCORE_SLACK and o[3] == 0]
