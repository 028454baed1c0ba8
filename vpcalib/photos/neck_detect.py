"""Neck registration with no marks: fret wires and strings found by line detection.

A photo with neither ArUco strips nor marked points is registered from its
own lines (:func:`register_lines`):

1. **Segments**: OpenCV's LSD (``cv2.createLineSegmentDetector``) on the photo
   scaled to :data:`MAX_SIDE_PX`.
2. **Neck direction**: the strings are the longest family of nearly parallel
   segments: the length²-weighted angle histogram's peak.
3. **Fretboard band**: across that direction, the densest run of string
   segments (length-weighted histogram above :data:`BAND_LEVEL` of its peak).
4. **Fret wires**: segments crossing the strings (more than
   :data:`WIRE_MIN_DEG` from them) inside the band, pooled by where their line
   meets the band's centre line; a wire needs support (summed segment length)
   of :data:`WIRE_SUPPORT` band widths (fingers hide parts of wires). Wires LSD
   misses (broken by strings and fingers into pieces too short for it) are added
   from a ridge profile of the band resampled along the wires
   (:func:`_ridge_wires`: a column bright against both neighbours on
   :data:`RIDGE_SHARE` of the band).
5. **Numbering** (the hard part: fret positions x_n = L (1 - 2^(-n/12)) seen
   through a 1-D projective map fix the wires' spacing *pattern* but not which
   wire is fret 1, the pattern being self-similar): RANSAC over triples of
   wires for the 1-D projective map from relative fret numbers, the
   orientation from the spacing (it shrinks towards the body); then the
   **nut** must be seen: the wire at the wide end counts as the nut only when
   its support spans the band (:data:`NUT_SUPPORT`; a nut is not hidden under
   fingers), the photo shows :data:`NUT_MARGIN` of a fret spacing beyond it
   with no wire there (the headstock), wire 1 is found next to it and at most
   one wire is skipped anywhere, and the board's width over the fret spacing
   (about 1.2 at fret 1, 2.9 at fret 12) agrees with the numbering
   (:data:`ASPECT_TOL`, and grows along it: :data:`ASPECT_MIN_SLOPE`), and
   the perspective must not magnify the body end (:data:`MAX_SCALE_RATIO`: a
   backwards read needs that to undo the shrinking spacing); both ends of the
   pattern are tried, and a photo where both pass is refused. Otherwise the photo is **refused**
   with the reason: a shifted numbering would put every finger on the wrong
   fret, and a refusal is better than a wrong "ok".
6. **Homography**: each numbered wire's line meets the band's two edges,
   taken as the fretboard edges (:meth:`NeckGeometry.half_width`); then
   :func:`vpcalib.photos.neck_lines.refine_with_strings` refits to the
   strings seen in the photo. The **bass side** (6th string) is the side
   away from the fretting hand: skin-coloured pixels (YCrCb) beside the band
   mark the treble side, where the palm is; refused when the two sides do not
   differ by :data:`SKIN_RATIO`.

Every step that cannot decide raises :class:`InputError` with a one-line reason.
"""
from __future__ import annotations

import math

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.photos.neck_lines import MIN_STRING_POINTS, string_points
from vpcalib.photos.neck_pose import NeckPoseResult, Registration, neck_point_mm, register_points

#: Everything runs on the photo scaled to at most this side, px (the registration is
#: returned in the full photo's pixels): the 4000 px photos took 1.4 s, and the ridge
#: profile and string search cost with the area. 1200 keeps every registration of the
#: 60 real photos as it was (1000 turned one 1280 px photo into a wrong read: refused
#: before, registered a fret off; the margins there are thin).
WORK_SIDE_PX = 1200
#: The photo is scaled to at most this side for line detection, px.
MAX_SIDE_PX = 800
#: ... and a smaller photo scaled up to this side (LSD finds more of the thin wires), px.
MIN_SIDE_PX = 0
#: String segments: within this angle of the neck direction, degrees ...
STRING_MAX_DEG = 4.0
#: ... and at least this fraction of the image's longer side.
STRING_MIN_FRAC = 0.04
#: The band: where the length-weighted string histogram exceeds this fraction of its peak.
BAND_LEVEL = 0.15
#: Gaps in it up to this fraction of the image's longer side are bridged (between strings).
BAND_GAP_FRAC = 0.05
DEBUG = False
#: Fret-wire segments: more than this angle from the strings, degrees.
WIRE_MIN_DEG = 50.0
#: Wire pieces at least this long, in band widths (the strings break a wire into pieces
#: about a sixth of the band long). The even-numbered photos did not tell 0.03 / 0.05 / 0.08
#: apart; 0.05 was chosen on all 60 (0.08: fewer registered, 0.03: one wrong read).
WIRE_MIN_PIECE = 0.05
#: Wire segments within this angle of the wires' length-weighted median angle, degrees.
WIRE_ANGLE_TOL_DEG = 8.0
#: Line pieces closer than this (band widths) along the neck are one wire (a nut's two edges).
WIRE_MERGE = 0.15
#: A wire needs this much summed segment length, in band widths.
WIRE_SUPPORT = 0.45
#: The nut needs this much.
NUT_SUPPORT = 0.7
#: The photo must show this many fret-1 spacings beyond the nut (the headstock).
NUT_MARGIN = 0.1
#: Numbered wires at most this many frets apart (2: one wire skipped) ...
MAX_GAP = 2
#: ... and wire 1 must be found next to the nut (False: wire 1 may be hidden under a finger
#: like any other wire; :data:`MIN_SCALE_RATIO` catches the numbering one fret off that
#: allows: on the even-numbered photos 2 more registered, 1 wrong without it, none with it).
WIRE1_REQUIRED = False
#: Largest misfit of a wire to the fitted 1-D map, in local fret spacings.
WIRE_TOL = 0.18
#: Fewest numbered wires (nut included) for a registration.
MIN_WIRES = 4
#: At least this fraction of the wires from the nut to the last one numbered must be found.
MIN_PRESENT = 0.6
#: The coarse fit (wires x band edges) is refused above this fraction of the image diagonal, RMS;
#: the strings found in the photo must then confirm it (refine_with_strings).
COARSE_DIAG_FRAC = 0.03
#: The photo's board width / fret spacing must be within this factor of the numbering's.
ASPECT_TOL = 1.45
#: ... and, where the numbered wires span this much of its log, grow with it at least
#: this slope (log measured vs log model; 1 = exactly, -1 = the neck read backwards; 0.5 the
#: midpoint between no growth and the model's).
ASPECT_MIN_RANGE = 0.12
ASPECT_MIN_SLOPE = 0.5
#: Largest scale ratio (px/mm at the last numbered wire over px/mm at the nut) accepted
#: (chosen on the even-numbered real photos; the odd ones validate it).
MAX_SCALE_RATIO = 1.075
#: Smallest scale ratio accepted: a numbering a fret too high (wire 1 hidden, a finger's edge
#: taken for it) needs the perspective to shrink the body end to explain the spacing. On
#: the even-numbered photos right reads had 0.75-1.04, the one such wrong read 0.58; the
#: odd ones validate it (right reads 0.70-1.04).
MIN_SCALE_RATIO = 0.65
#: Each string's support along the registration, over the mean, at least (the weakest string).
MIN_STRING_SHARE = 0.3
#: The best string shift's weakest-string share must beat the runner-up's by this much: on
#: the even-numbered photos the reads with the strings one or two off won by 0.06 and 0.10,
#: the right ones by 0.16 or more; the odd ones validate it.
STRING_MARGIN = 0.13
#: Ridge wires (:func:`_ridge_wires`): neighbours this many band widths away ...
#: Chosen on the even-numbered photos (6/30 registered, none wrong, at 0.05 / 6 / 0.45; the
#: neighbours 0.04-0.06 / 6-8 / 0.4-0.45 register 4-6 and none wrong; a share of 0.3 lets
#: in wrong reads, so it is kept well above that); the odd ones validate it.
RIDGE_OFF = 0.05
#: ... darker by this much, gray levels ...
RIDGE_MIN_GRAY = 6.0
#: ... on at least this share of the band (1: ridge wires off).
RIDGE_SHARE = 0.45
#: Tilts of the wires (from square across the strings) tried by the ridge profile, degrees.
RIDGE_TILTS_DEG = tuple(range(-15, 16, 3))
#: The nut's ridge profile: neighbours this many band widths away (a nut is a wide bar;
#: 0: the nut from LSD only); a nut needs :data:`NUT_SUPPORT` of the band there.
NUT_RIDGE_OFF = 0.12
#: Skin fraction on the hand's side over the other side, at least ...
SKIN_RATIO = 1.5
#: ... or at least this, with the wound strings (6th-4th) on the other side at least
#: :data:`BASS_HEAVIER` times as bright (summed across each string) as the plain ones: on
#: the 25 photos registered either way the wound strings came out 1.75-5.4x on 16, but
#: below 1 on 6, so it only confirms. Chosen on the even-numbered photos (skin 1.14 and
#: 1.23: 2.53 right, 0.92 refused); the odd ones validate it.
SKIN_RATIO_WEAK = 1.1
BASS_HEAVIER = 1.5


def _segments(gray) -> tuple:
    """LSD segments (N, 4) px (x0, y0, x1, y1) in the photo's pixels."""
    import cv2

    s = min(1.0, MAX_SIDE_PX / max(gray.shape))
    if max(gray.shape) < MIN_SIDE_PX:
        s = MIN_SIDE_PX / max(gray.shape)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    g = cv2.resize(gray, None, fx=s, fy=s, interpolation=interp) if s != 1 else gray
    seg = cv2.createLineSegmentDetector().detect(g)[0]
    return (np.zeros((0, 4)) if seg is None else seg.reshape(-1, 4) / s), s


def _axes(seg, shape) -> tuple:
    """(e (2,) along the strings, n (2,) across, band (w0, w1) px across) or raise."""
    d = seg[:, 2:] - seg[:, :2]
    L = np.hypot(d[:, 0], d[:, 1])
    ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)
    hist, edges = np.histogram(ang, bins=180, range=(0, np.pi), weights=L ** 2)
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    th0 = edges[int(np.argmax(hist))] + 0.5 * np.pi / 180
    dang = np.abs(((ang - th0) + np.pi / 2) % np.pi - np.pi / 2)
    st = (dang < math.radians(STRING_MAX_DEG)) & (L > STRING_MIN_FRAC * max(shape))
    if st.sum() < 4:
        raise InputError(f"only {int(st.sum())} string-like lines found: no neck in view")
    # refine the direction: length-weighted mean of the string segments' angles
    th = th0 + float(np.average(((ang[st] - th0) + np.pi / 2) % np.pi - np.pi / 2, weights=L[st]))
    e = np.array([math.cos(th), math.sin(th)])
    nrm = np.array([-e[1], e[0]])
    w = 0.5 * (seg[st, :2] + seg[st, 2:]) @ nrm
    bw = max(2.0, 0.01 * max(shape))
    bins = np.arange(w.min() - bw, w.max() + 2 * bw, bw)
    h, be = np.histogram(w, bins=bins, weights=L[st])
    h = np.convolve(h, np.ones(3) / 3, mode="same")
    k = int(np.argmax(h))
    above = np.nonzero(h > BAND_LEVEL * h[k])[0]
    gap = max(1, int(round(BAND_GAP_FRAC * max(shape) / bw)))   # the gaps between strings
    lo = hi = k
    while True:
        nxt = above[(above < lo) & (above >= lo - gap)]
        if not len(nxt):
            break
        lo = int(nxt.min())
    while True:
        nxt = above[(above > hi) & (above <= hi + gap)]
        if not len(nxt):
            break
        hi = int(nxt.max())
    w0, w1 = float(be[lo]), float(be[hi + 1])
    if w1 - w0 < 0.05 * min(shape):
        raise InputError(f"the fretboard band is {w1 - w0:.0f} px wide: too thin to register")
    return e, nrm, (w0, w1)


def _skin_mask(image):
    """Skin-coloured pixels (H, W) bool (YCrCb box), or None for a gray photo."""
    import cv2

    if image.ndim != 3:
        return None
    ycc = cv2.cvtColor(image, cv2.COLOR_BGR2YCrCb)
    return (ycc[..., 1] > 135) & (ycc[..., 1] < 180) & (ycc[..., 2] > 85) & (ycc[..., 2] < 135)


def _finger_edges(seg, skin, off_px: float) -> np.ndarray:
    """(N,) bool: segments with skin on one side and none on the other (a finger's outline)."""
    if skin is None or len(seg) == 0:
        return np.zeros(len(seg), bool)
    h, w = skin.shape
    d = seg[:, 2:] - seg[:, :2]
    L = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    nv = np.stack([-d[:, 1], d[:, 0]], 1) / L[:, None]
    t = np.linspace(0.1, 0.9, 9)
    P = seg[:, None, :2] + t[None, :, None] * d[:, None, :]            # (N, 9, 2)
    side = []
    for sgn in (-1.0, 1.0):
        Q = P + sgn * off_px * nv[:, None, :]
        x = np.clip(Q[..., 0].round().astype(int), 0, w - 1)
        y = np.clip(Q[..., 1].round().astype(int), 0, h - 1)
        side.append(skin[y, x].mean(1))
    a, b = side
    return ((a > 0.6) & (b < 0.3)) | ((b > 0.6) & (a < 0.3))


def _wires(seg, e, nrm, band, skin=None) -> tuple:
    """Wire lines: (u at the band centre (K,), support px (K,), line points (K, 2, 2) at w0 and w1)."""
    w0, w1 = band
    bw = w1 - w0
    wc = 0.5 * (w0 + w1)
    d = seg[:, 2:] - seg[:, :2]
    L = np.hypot(d[:, 0], d[:, 1])
    cosang = np.abs(d @ e) / np.maximum(L, 1e-9)
    mid = 0.5 * (seg[:, :2] + seg[:, 2:])
    wm = mid @ nrm
    ok = (cosang < math.cos(math.radians(WIRE_MIN_DEG))) & (L > WIRE_MIN_PIECE * bw) & (wm > w0) & (wm < w1)
    ok &= ~_finger_edges(seg, skin, max(2.0, 0.02 * bw))
    # fret wires are nearly parallel in the photo (their vanishing point is far); finger
    # outlines and shadows cross the board at any angle: keep those near the wires' consensus
    med = 0.0
    if ok.sum() >= 3:
        a = np.arctan2(d[:, 1], d[:, 0])
        rel = np.mod(a - math.atan2(nrm[1], nrm[0]) + np.pi / 2, np.pi) - np.pi / 2
        order = np.argsort(rel[ok])
        cw = np.cumsum(L[ok][order])
        med = float(rel[ok][order][np.searchsorted(cw, 0.5 * cw[-1])])
        ok &= np.abs(rel - med) < math.radians(WIRE_ANGLE_TOL_DEG)
    if ok.sum() == 0:
        return np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), med
    p0, p1 = seg[ok, :2], seg[ok, 2:]
    a0, a1 = p0 @ nrm, p1 @ nrm
    den = np.where(np.abs(a1 - a0) > 1e-9, a1 - a0, 1e-9)
    uc = (p0 + ((wc - a0) / den)[:, None] * (p1 - p0)) @ e
    Ls = L[ok]
    order = np.argsort(uc)
    groups, cur = [], [order[0]]
    for i in order[1:]:
        if uc[i] - uc[cur[-1]] < WIRE_MERGE * bw:
            cur.append(i)
        else:
            groups.append(cur)
            cur = [i]
    groups.append(cur)
    us, sup, lines = [], [], []
    for g in groups:
        g = np.asarray(g)
        s = float(Ls[g].sum())
        if s < WIRE_SUPPORT * bw:
            continue
        # the wire's line: total-least-squares through its segments' end points
        P = np.concatenate([p0[g], p1[g]])
        c = np.average(P, axis=0, weights=np.concatenate([Ls[g], Ls[g]]))
        v = np.linalg.svd(P - c)[2][0]
        ends = []
        for w in (w0, w1):
            t = (w - c @ nrm) / (v @ nrm if abs(v @ nrm) > 1e-9 else 1e-9)
            ends.append(c + t * v)
        us.append(float(np.average(uc[g], weights=Ls[g])))
        sup.append(s)
        lines.append(ends)
    return np.asarray(us), np.asarray(sup), np.asarray(lines, float).reshape(-1, 2, 2), med


def _ridge_wires(gray, e, nrm, band, tilt_rad: float) -> tuple:
    """Wires found as thin bright ridges across the band (LSD misses wires broken into
    pieces shorter than it resolves): the band resampled along the wires' tilt, each
    sample a ridge when brighter than both neighbours :data:`RIDGE_OFF` band widths away
    by :data:`RIDGE_MIN_GRAY`; a wire is a column where at least :data:`RIDGE_SHARE` of the
    band is ridge (fingers hide the rest), a local maximum. Same outputs as :func:`_wires`
    (support = that share x band width)."""
    import cv2

    w0, w1 = band
    bw = w1 - w0
    wc = 0.5 * (w0 + w1)
    h, w = gray.shape
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    cu = corners @ e
    uu = np.arange(cu.min(), cu.max(), 1.0)
    ww = np.linspace(w0 + 0.05 * bw, w1 - 0.05 * bw, 40)
    k = max(2, int(round(RIDGE_OFF * bw)))
    g32 = gray.astype(np.float32)

    def profile(tilt, k=k, share=RIDGE_SHARE):
        t = math.tan(tilt)
        U = uu[None, :] + (ww[:, None] - wc) * t
        X = U[..., None] * e + ww[:, None, None] * nrm                  # (40, Nu, 2)
        R = cv2.remap(g32, X[..., 0].astype(np.float32), X[..., 1].astype(np.float32),
                      cv2.INTER_LINEAR, borderValue=-1e4)
        inside = (R > -1e3)
        left, right = np.roll(R, k, 1), np.roll(R, -k, 1)
        ridge = (R - left > RIDGE_MIN_GRAY) & (R - right > RIDGE_MIN_GRAY) & inside & (left > -1e3) & (right > -1e3)
        f = ridge.mean(0)
        f = np.maximum(f, np.maximum(np.roll(f, 1), np.roll(f, -1)))    # a wire a pixel off its column
        peaks = [i for i in range(len(f)) if f[i] >= share and f[i] == f[max(0, i - k):i + k + 1].max()]
        return (len(peaks), float(f[peaks].sum()) if peaks else 0.0), f, peaks, t

    # the wires' tilt: LSD's consensus when it has one, else (a finger's outline can take
    # it) the tilt whose profile shows the most wires
    cands = [tilt_rad] + [math.radians(a) for a in RIDGE_TILTS_DEG]
    profs = [profile(a) for a in cands]
    best = max(profs, key=lambda r: r[0])
    _, f, peaks, t = profs[0] if profs[0][0][0] >= best[0][0] else best
    tilt = math.atan(t)
    us, sup, lines = [], [], []
    for i in peaks:
        if us and uu[i] - us[-1] < WIRE_MERGE * bw:
            continue
        us.append(float(uu[i]))
        sup.append(float(f[i]) * bw)
        lines.append([(uu[i] + (wv - wc) * t) * e + wv * nrm for wv in (w0, w1)])
    if NUT_RIDGE_OFF > 0:
        # the nut: a bar several times a wire's width (its neighbours further off), full width
        kn = max(3, int(round(NUT_RIDGE_OFF * bw)))
        _, fn, pn, _ = profile(tilt, kn, NUT_SUPPORT)
        for i in pn:
            near = [j for j in range(len(us)) if abs(us[j] - uu[i]) < WIRE_MERGE * bw]
            if near:
                sup[near[0]] = max(sup[near[0]], float(fn[i]) * bw)
                continue
            us.append(float(uu[i]))
            sup.append(float(fn[i]) * bw)
            lines.append([(uu[i] + (wv - wc) * t) * e + wv * nrm for wv in (w0, w1)])
        o = np.argsort(us)
        us, sup, lines = [us[j] for j in o], [sup[j] for j in o], [lines[j] for j in o]
    return np.asarray(us), np.asarray(sup), np.asarray(lines, float).reshape(-1, 2, 2)


def _merge_wires(a: tuple, b: tuple, bw: float) -> tuple:
    """The LSD wires ``a`` plus the ridge wires ``b`` not within :data:`WIRE_MERGE` of one."""
    ua, sa, la = a
    ub, sb, lb = b
    keep = [i for i in range(len(ub)) if not len(ua) or np.min(np.abs(ua - ub[i])) >= WIRE_MERGE * bw]
    sa = np.array(sa, float)
    for i in range(len(ub)):            # a wire both found: the larger support (a nut LSD breaks up)
        if len(ua) and np.min(np.abs(ua - ub[i])) < WIRE_MERGE * bw:
            j = int(np.argmin(np.abs(ua - ub[i])))
            sa[j] = max(sa[j], sb[i])
    u = np.concatenate([ua, ub[keep]])
    o = np.argsort(u)
    return u[o], np.concatenate([sa, sb[keep]])[o], np.concatenate([la, lb[keep]])[o]


def _fit1d(X, U):
    """u = (a X + b) / (c X + 1), least squares; (a, b, c)."""
    A = np.column_stack([X, np.ones_like(X), -U * X])
    return np.linalg.lstsq(A, U, rcond=None)[0]


def _pred(sol, X):
    a, b, c = sol
    return (a * X + b) / (c * X + 1.0)


def _number(u, neck: NeckGeometry, flip: bool) -> tuple:
    """Relative fret numbers of the wires at ``u`` (sorted ascending), the nut taken at the
    low-u end (``flip`` False) or the high-u end: (rel (K,) int, -99 = not on the map; flip),
    or None."""
    n = len(u)
    best = None
    rng = np.arange(-2, 23)
    for flip in (flip,):
        uu = -u[::-1] if flip else u           # after the flip, u grows towards the body
        for i in range(n - 2):
            for j in range(i + 1, min(i + 4, n - 1)):
                for k in range(j + 1, min(j + 4, n)):
                    for g1 in (1, 2, 3):
                        for g2 in (1, 2, 3):
                            X = np.array(neck.fret_x(np.array([5, 5 + g1, 5 + g1 + g2], float)))
                            sol = _fit1d(X, uu[[i, j, k]])
                            P = _pred(sol, neck.fret_x(rng + 5.0))
                            if not np.all(np.diff(P) > 0):
                                continue
                            sp = np.gradient(P)
                            dist = np.abs(uu[:, None] - P[None, :])
                            jm = np.argmin(dist, 1)
                            ok = dist[np.arange(n), jm] < WIRE_TOL * sp[jm]
                            # one wire per fret number: of two taking the same, the nearer
                            dm = dist[np.arange(n), jm]
                            for q in np.nonzero(ok)[0]:
                                same = ok & (jm == jm[q])
                                if same.sum() > 1 and dm[q] > dm[same].min():
                                    ok[q] = False
                            score = int(ok.sum()) - 1e-3 * float(np.sum(dist[np.arange(n), jm][ok] / sp[jm][ok]))
                            if best is None or score > best[0]:
                                best = (score, flip, jm, ok)
    if best is None:
        return None
    _, flip, jm, ok = best
    rel = np.where(ok, rng[jm], -99)
    if flip:
        rel = rel[::-1]
    return rel, flip


def _skin_fraction(image, e, nrm, band, side: int, umin: float, umax: float) -> float:
    """Fraction of skin-coloured pixels in a strip one band wide beside the band."""
    import cv2

    if image.ndim != 3:
        return float("nan")
    h, w = image.shape[:2]
    w0, w1 = band
    bw = w1 - w0
    lo, hi = (w1, w1 + bw) if side > 0 else (w0 - bw, w0)
    yy, xx = np.mgrid[0:h:2, 0:w:2]
    P = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    a, b = P @ nrm, P @ e
    m = (a > lo) & (a < hi) & (b > umin) & (b < umax)
    if m.sum() < 20:
        return float("nan")
    ycc = cv2.cvtColor(image, cv2.COLOR_BGR2YCrCb)[0:h:2, 0:w:2].reshape(-1, 3)[m]
    skin = (ycc[:, 1] > 135) & (ycc[:, 1] < 180) & (ycc[:, 2] > 85) & (ycc[:, 2] < 135)
    return float(skin.mean())


def register_lines(image, neck: NeckGeometry, *, refine: bool = True) -> Registration:
    """Register a photo from the fret wires and strings it shows (module doc).

    Parameters
    ----------
    image : ndarray (H, W, 3) uint8 BGR (or (H, W) gray: the bass side then cannot be told)
    neck : NeckGeometry

    Returns
    -------
    Registration
        ``extra``: ``model`` ("lines" or "lines+strings"), ``wires`` (the numbered
        wires: fret numbers), ``refuse_px``, ``skin`` (treble/bass side fractions).

    Raises
    ------
    InputError
        With a one-line reason when any step cannot decide (no neck, too few wires,
        the nut not seen, the bass side unclear, a fit far off).
    """
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise InputError(f"a photo must be 8-bit gray or BGR, got {image.dtype} of shape {image.shape}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    try:
        # a bounded working resolution: the photos run from 226 px to 4000 px wide, and the
        # thresholds (in band widths) need not care, but the time does
        s = min(1.0, WORK_SIDE_PX / max(image.shape[:2]))
        small = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else image
        return _to_full_px(_register_lines(small, neck, refine), s)
    except cv2.error as e:
        raise InputError(f"OpenCV failed on the photo: {str(e).strip().splitlines()[-1][:100]}") from None


def _to_full_px(reg: Registration, s: float) -> Registration:
    """``reg`` found on the photo scaled by ``s``, in the full photo's pixels."""
    if s == 1:
        return reg
    S = np.diag([s, s, 1.0])
    H = reg.H_img_to_neck @ S
    extra = dict(reg.extra, refuse_px=float(reg.extra["refuse_px"]) / s,
                 points=[dict(p, xy_px=[float(p["xy_px"][0]) / s, float(p["xy_px"][1]) / s])
                         for p in reg.extra["points"]])
    return Registration(H / H[2, 2], None, None, reg.rms_px / s, reg.n_points, extra)


def _register_lines(image, neck: NeckGeometry, refine: bool) -> Registration:
    import cv2

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    seg, _ = _segments(gray)
    if len(seg) < 10:
        raise InputError(f"only {len(seg)} line segments in the photo")
    e, nrm, band = _axes(seg, gray.shape)
    bw = band[1] - band[0]
    u, sup, lines, tilt = _wires(seg, e, nrm, band, _skin_mask(image))
    if RIDGE_SHARE < 1:
        u, sup, lines = _merge_wires((u, sup, lines), _ridge_wires(gray, e, nrm, band, tilt), bw)
    if len(u) < MIN_WIRES:
        raise InputError(f"{len(u)} fret wires found across the strings; need {MIN_WIRES}")
    done, why = [], []
    for flip in (False, True):
        try:
            done.append(_nut_and_numbers(u, sup, lines, bw, neck, flip, e, gray.shape))
        except InputError as ex:
            why.append(ex.message)
    if len(done) == 2:
        raise InputError("a nut-like line at both ends of the fret pattern: fret numbering ambiguous")
    if not done:
        raise InputError(min(why, key=len) if why else "no fret pattern") if not DEBUG else InputError(" // ".join(why))
    wires, U, checks = done[0]
    # the bass side: away from the hand
    umin, umax = float(min(U)), float(max(U))
    if image.ndim != 3:
        raise InputError("a gray photo: the fretting hand's skin colour is needed to tell the 6th string "
                         "from the 1st")
    s_hi = _skin_fraction(image, e, nrm, band, +1, umin, umax)
    s_lo = _skin_fraction(image, e, nrm, band, -1, umin, umax)
    weak_side = max(s_hi, s_lo) < SKIN_RATIO * min(s_hi, s_lo)
    if not (max(s_hi, s_lo) >= SKIN_RATIO_WEAK * min(s_hi, s_lo) and max(s_hi, s_lo) > 0.05):
        raise InputError(f"the fretting hand's side is unclear (skin {s_lo:.2f} / {s_hi:.2f} beside the "
                         "neck): cannot tell the 6th string from the 1st")
    treble_is_w1 = s_hi > s_lo
    points = []
    for n, (p_w0, p_w1) in sorted(wires.items()):
        for p, is_w1 in ((p_w0, False), (p_w1, True)):
            edge = "treble" if is_w1 == treble_is_w1 else "bass"
            if n == 0:
                points.append({"kind": "fret_edge", "fret": 0, "edge": edge, "xy_px": [float(p[0]), float(p[1])]})
            else:
                points.append({"kind": "fret_edge", "fret": n, "edge": edge, "xy_px": [float(p[0]), float(p[1])]})
    Q = np.array([neck_point_mm(p, neck)[:2] for p in points])
    P = np.array([p["xy_px"] for p in points], float)
    try:
        Hn, _ = cv2.findHomography(Q, P, 0)
    except cv2.error as ex:
        raise InputError(f"OpenCV could not fit the wires: {str(ex).splitlines()[-1][:80]}") from None
    if Hn is None:
        raise InputError("could not fit a homography to the wires found")
    pr = cv2.perspectiveTransform(Q.reshape(-1, 1, 2), Hn).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((pr - P) ** 2, 1))))
    refuse_px = max(3.0, COARSE_DIAG_FRAC * float(np.hypot(*gray.shape)))
    if not rms <= refuse_px:
        raise InputError(f"the wires found fit the neck geometry only to {rms:.1f} px RMS (refused above "
                         f"{refuse_px:.1f} px)")
    H = np.linalg.inv(Hn)
    extra = {"plane_z_mm": 0.0, "model": "lines", "refuse_px": refuse_px, "wires": sorted(wires),
             "skin": [round(min(s_hi, s_lo), 3), round(max(s_hi, s_lo), 3)], "points": points,
             "checks": checks}
    reg = Registration(H / H[2, 2], None, None, rms, len(points), extra)
    if refine:
        reg = _refine_strings(image, reg, neck, points, max(wires))
    if weak_side:
        # skin on both sides (the thumb over the bass edge): the wound strings must confirm it
        heavy = _bass_over_treble(image, reg, neck, max(wires))
        reg.extra["bass_over_treble"] = round(heavy, 3)
        if not heavy >= BASS_HEAVIER:
            raise InputError(f"the fretting hand's side is unclear (skin {s_lo:.2f} / {s_hi:.2f} beside the "
                             f"neck, strings' brightness {heavy:.2f}): cannot tell the 6th string from the 1st")
    return reg


def _bass_over_treble(image, reg: Registration, neck: NeckGeometry, n_frets: int) -> float:
    """The wound strings' (6th-4th) summed brightness above the board over the plain ones'
    (3rd-1st), along the registration from the nut to wire ``n_frets`` (the median over 30
    cross-sections of each string's profile): the wound strings are about twice as thick."""
    import cv2

    gray = (cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image).astype(np.float32)
    Hinv = np.linalg.inv(reg.H_img_to_neck)
    xs = np.linspace(0.1 * float(neck.fret_x(1)), float(neck.fret_x(max(n_frets, 1))), 30)
    offs = np.linspace(-0.5, 0.5, 21)                   # string spacings across each string
    X, O = np.meshgrid(xs, offs, indexing="ij")
    sp = neck.string_y(1, X) - neck.string_y(0, X)
    out = []
    for j in range(N_STRINGS):
        P = np.stack([X, neck.string_y(j, X) + O * sp], -1).reshape(-1, 1, 2)
        Q = cv2.perspectiveTransform(P.astype(float), Hinv).reshape(-1, 2).astype(np.float32)
        v = cv2.remap(gray, Q[:, :1], Q[:, 1:], cv2.INTER_LINEAR).reshape(X.shape)
        base = np.minimum(v[:, :4].mean(1), v[:, -4:].mean(1))
        out.append(float(np.median(np.clip(v[:, 6:15] - base[:, None], 0, None).sum(1))))
    return sum(out[:3]) / max(sum(out[3:]), 1e-9)


def _string_support(image, reg: Registration, neck: NeckGeometry, n_frets: int) -> np.ndarray:
    """(6,) string points found along each string's predicted curve (index 0 = 6th string)."""
    src, _, _ = string_points(image, reg, neck, n_frets)
    out = np.zeros(N_STRINGS, int)
    for x, y in src:
        k = int(np.argmin([abs(float(neck.string_y(j, x)) - y) for j in range(N_STRINGS)]))
        out[k] += 1
    return out


def _refit(image, reg: Registration, neck: NeckGeometry, Q, P, n_frets: int):
    """``reg`` refitted by RANSAC to the strings found along it plus the wire points
    (Q (M, 2) mm <-> P (M, 2) px), as :func:`vpcalib.photos.neck_lines.refine_with_strings`;
    None when too few string points agree or the wire points fit worse than ``refuse_px``."""
    import cv2

    src, dst, sp_px = string_points(image, reg, neck, n_frets)
    if len(src) < MIN_STRING_POINTS:
        return None
    try:
        Hn, mask = cv2.findHomography(np.concatenate([src, Q]), np.concatenate([dst, P]), cv2.RANSAC,
                                      max(1.5, 0.25 * sp_px))
    except cv2.error:
        return None
    if Hn is None or int(mask[: len(src)].sum()) < MIN_STRING_POINTS:
        return None
    pr = cv2.perspectiveTransform(np.asarray(Q, float).reshape(-1, 1, 2), Hn).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((pr - P) ** 2, 1))))
    if not rms <= float(reg.extra["refuse_px"]):
        return None
    H = np.linalg.inv(Hn)
    extra = dict(reg.extra, model="lines+strings", n_string_points=int(mask[: len(src)].sum()))
    return Registration(H / H[2, 2], None, None, rms, reg.n_points, extra)


def _refine_strings(image, reg: Registration, neck: NeckGeometry, points: list, n_frets: int) -> Registration:
    """The coarse registration refitted to the strings seen, with the across-board offset
    checked: the band's edges may sit a string inside or outside the board's edges, and a
    refit then locks onto the neighbouring strings, leaving one outer string with no
    support. The band edges are tried as the board edges and shifted by one string spacing
    either way (wire points and coarse fit moved together); the refit whose weakest string
    is best supported is kept, and the photo is refused when none has all six strings
    (:data:`MIN_STRING_SHARE` of the mean) or when the runner-up is within
    :data:`STRING_MARGIN` of it (a string-shifted fit puts every finger on the wrong string)."""
    sp = float(neck.string_y(1, 0.0) - neck.string_y(0, 0.0))
    Q0 = np.array([neck_point_mm(p, neck)[:2] for p in points])
    P = np.array([p["xy_px"] for p in points], float)
    best, scores = None, []
    for shift in (0.0, -sp, sp):
        T = np.array([[1.0, 0, 0], [0, 1.0, shift], [0, 0, 1.0]])
        H = T @ reg.H_img_to_neck
        cand = Registration(H / H[2, 2], None, None, reg.rms_px, reg.n_points, dict(reg.extra))
        r = _refit(image, cand, neck, Q0 + [0.0, shift], P, n_frets)
        if r is None:
            continue
        sup = _string_support(image, r, neck, n_frets)
        score = float(sup.min()) / max(float(sup.mean()), 1.0)
        scores.append(score)
        if best is None or score > best[0]:
            best = (score, r, shift)
    if best is None:
        raise InputError("the strings in the photo do not confirm the wires' registration")
    score, r, shift = best
    if score < MIN_STRING_SHARE:
        raise InputError(f"not all six strings found along the registration (weakest {score:.2f} of the mean): "
                         "string numbering ambiguous")
    second = sorted(scores)[-2] if len(scores) > 1 else 0.0
    if score - second < STRING_MARGIN:
        raise InputError(f"the strings fit about as well one string over (weakest string {score:.2f} against "
                         f"{second:.2f} of the mean): string numbering ambiguous")
    r.extra.update(string_shift_mm=round(shift, 2), string_share=round(score, 3))
    return r

def _nut_and_numbers(u, sup, lines, bw, neck: NeckGeometry, flip: bool, e, shape) -> tuple:
    """({fret number: wire line (2, 2)}, u of the numbered wires) with the nut at one end
    (``flip``), or raise InputError (module doc, step 5)."""
    num = _number(u, neck, flip)
    if num is None or int((num[0] > -99).sum()) < MIN_WIRES:
        raise InputError("the wires found do not follow the fret spacing of the neck")
    rel, _ = num
    on = rel > -99
    r0 = int(rel[on].min())
    k0 = int(np.nonzero(rel == r0)[0][0])
    if sup[k0] < NUT_SUPPORT * bw:
        raise InputError(f"the nut is not seen (the line at the wide end of the fret pattern spans "
                         f"{sup[k0] / bw:.2f} of the board, a nut {NUT_SUPPORT}): fret numbering ambiguous")
    U = u[on]
    R = rel[on].astype(float) - r0
    sgn = -1.0 if flip else 1.0
    sol = _fit1d(neck.fret_x(R), sgn * U)
    u_at = lambda x: sgn * float(_pred(sol, np.array([x], float))[0])  # noqa: E731
    sp1 = abs(u_at(-float(neck.fret_x(1))) - u[k0])        # a fret-1 spacing behind the nut, px
    corners = np.array([[0, 0], [shape[1], 0], [0, shape[0]], [shape[1], shape[0]]], float)
    cu = corners @ e
    beyond = u[k0] - sgn * NUT_MARGIN * sp1
    if not (cu.min() < beyond < cu.max()):
        raise InputError("the nut candidate is at the photo's edge (the headstock is not in view): fret "
                         "numbering ambiguous")
    if np.any((sgn * (u[k0] - u) > 0.3 * sp1) & (sgn * (u[k0] - u) < 1.3 * sp1)):
        raise InputError("a wire beyond the nut candidate: fret numbering ambiguous")
    wires = {int(rel[k] - r0): lines[k] for k in range(len(u)) if rel[k] > -99}
    # the run from the nut: wires past a gap of more than one missing wire are not numbered
    # (hidden under the hand, or lines off the board that fit the pattern by chance)
    ns = sorted(wires)
    cut = next((i for i in range(1, len(ns)) if ns[i] - ns[i - 1] > MAX_GAP), len(ns))
    wires = {n: wires[n] for n in ns[:cut]}
    if len(wires) < MIN_WIRES:
        raise InputError(f"{len(wires)} wires in a run from the nut; need {MIN_WIRES}")
    if len(wires) < MIN_PRESENT * (max(wires) + 1):
        raise InputError(f"only {len(wires)} of wires 0..{max(wires)} found: fret pattern ambiguous")
    ns = sorted(wires)
    if (WIRE1_REQUIRED and 1 not in wires) or min(ns[1:]) > MAX_GAP or max(np.diff(ns)) > MAX_GAP:
        raise InputError("wire 1 missing or wires skipped in the fret pattern: fret numbering ambiguous")
    # perspective along the neck: the scale (px per mm) at the last wire over that at the nut.
    # A backwards read takes the narrow end's small spacings for the nut's wide ones, so it
    # needs the perspective to magnify the far end to explain them (scale ratio well above 1);
    # on the even-numbered real photos right reads had 0.91-1.04, backwards 1.11-1.47
    ns = sorted(wires)
    uu = np.array([float(np.mean(lines_u(wires[k], e))) for k in ns])
    a_, b_, c_ = _fit1d(neck.fret_x(np.array(ns, float)), sgn * uu)
    scale_ratio = ((c_ * float(neck.fret_x(0)) + 1.0) / (c_ * float(neck.fret_x(max(ns))) + 1.0)) ** 2
    if scale_ratio < MIN_SCALE_RATIO:
        raise InputError(f"this numbering needs the body end shrunk to {scale_ratio:.2f}x: the wires may be "
                         "numbered a fret off")
    if not scale_ratio <= MAX_SCALE_RATIO:
        raise InputError(f"this numbering needs the body end magnified {scale_ratio:.2f}x: the neck may be "
                         "read backwards")
    # the board's width over the fret spacing grows along the neck (about 1.2 at fret 1, 2.9 at
    # fret 12): the numbering must agree with the photo's within ASPECT_TOL
    ns = sorted(wires)
    ratio, models = [], []
    for a, b in zip(ns[:-1], ns[1:]):
        sp_px = abs(float(np.mean(lines_u(wires[b], e))) - float(np.mean(lines_u(wires[a], e))))
        if sp_px <= 0:
            continue
        xm = 0.5 * float(neck.fret_x(a) + neck.fret_x(b))
        model = 2.0 * float(neck.half_width(xm)) / float(neck.fret_x(b) - neck.fret_x(a))
        ratio.append((bw / sp_px) / model)
        models.append(model)
    lm = np.log(models)
    if len(lm) >= 3 and np.ptp(lm) > ASPECT_MIN_RANGE:
        slope = float(np.polyfit(lm, np.log(np.array(ratio) * np.array(models)), 1)[0])
        if slope < ASPECT_MIN_SLOPE:
            raise InputError(f"the board's width over the fret spacing changes along the neck against this "
                             f"numbering (slope {slope:.2f}): fret numbering ambiguous")
    if ratio and not (1.0 / ASPECT_TOL <= float(np.median(ratio)) <= ASPECT_TOL):
        raise InputError(f"the board's width over the fret spacing is {np.median(ratio):.2f} x that of this "
                         "numbering: fret numbering ambiguous")
    checks = {"scale_ratio": round(float(scale_ratio), 3),
              "aspect": round(float(np.median(ratio)), 3) if ratio else None}
    return wires, U, checks


def lines_u(line, e) -> np.ndarray:
    """u (along the neck) of a wire line's two end points."""
    return np.asarray(line) @ e


def neck_pose_from_lines(image, neck: NeckGeometry, camera, *, where: str = "") -> NeckPoseResult:
    """The neck pose (known ``camera``) from the photo's lines: :func:`register_lines`'s
    numbered wire points registered with the camera
    (:func:`vpcalib.photos.neck_pose.register_points`); ``ok`` False with the reason
    when the photo is refused."""
    try:
        reg = register_lines(image, neck)
        reg = register_points(reg.extra["points"], neck, camera, renumber=False,
                              where=f"{where}: line detection", what="the wires and strings found")
    except InputError as e:
        return NeckPoseResult(False, None, None, (), "lines", f"line detection refused: {e.message}")
    return NeckPoseResult(True, reg.pose, reg.rms_px, (), "lines", "", where)
