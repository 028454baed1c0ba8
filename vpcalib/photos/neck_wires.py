"""The neck's lines in a photo: its direction, the fretboard band, and the fret wires
across it (the line-finding half of :func:`vpcalib.photos.neck_detect.register_lines`).

1. **Segments** (:func:`find_segments`): OpenCV's LSD (``cv2.createLineSegmentDetector``)
   on the photo scaled to :data:`MAX_SIDE_PX`.
2. **Neck direction** (:func:`neck_axes`): the strings are the longest family of nearly
   parallel segments: the length²-weighted angle histogram's peak.
3. **Fretboard band**: across that direction, the densest run of string segments
   (length-weighted histogram above :data:`BAND_LEVEL` of its peak).
4. **Fret wires** (:func:`lsd_wires`): segments crossing the strings (more than
   :data:`WIRE_MIN_DEG` from them) inside the band, pooled by where their line meets the
   band's centre line; a wire needs support (summed segment length) of
   :data:`WIRE_SUPPORT` band widths (fingers hide parts of wires). Wires LSD misses
   (broken by strings and fingers into pieces too short for it) are added from a ridge
   profile of the band resampled along the wires (:func:`ridge_wires`: a column bright
   against both neighbours on :data:`RIDGE_SHARE` of the band, at the tilt of the wires
   that shows the most of them), and the nut from the same profile at a wider scale
   (:data:`NUT_RIDGE_OFF`: a nut is a bar several wires wide).
5. **Wire contrast** (:func:`wire_strength`): the bright bump of each line's profile along
   the neck; the nut must stand out from the wires (a clean wire taken for a hidden nut
   would number every fret one low).
6. **Profile wires** (:func:`profile_wires`): where those wires do not register, the
   profile along the strings summed across them; its peaks fill the gaps between the
   wires found (fingers break a wire into pieces too short for LSD and the ridge share).
7. **Board edges** (:func:`board_band`): where the band does not register, the board's
   edges from where the wires end (the band from the strings can take in a hand above the
   neck).
8. **Strings' convergence** (:func:`string_convergence`): how the band widens along the neck
   (the strings' fan times the perspective), against which the numbering's perspective is
   checked.

Positions: ``u`` along the strings (unit vector ``e``), ``w`` across them (``n``), image px.
"""
from __future__ import annotations

import math

import numpy as np

from vpcalib.core.errors import InputError

#: The photo is scaled to at most this side for line detection, px.
MAX_SIDE_PX = 800
#: ... and a smaller photo scaled up to this side (LSD finds more of the thin wires), px.
MIN_SIDE_PX = 0
#: String segments: within this angle of the neck direction, degrees ...
STRING_MAX_DEG = 4.0
#: ... and at least this fraction of the image's longer side.
STRING_MIN_FRAC = 0.04
#: Fewest string segments in the band for :func:`string_convergence` ...
CONVERGENCE_MIN_SEGMENTS = 20
#: ... and the spread (standard deviation) of where they cross the band, in band widths (six
#: strings evenly across it: 0.29).
CONVERGENCE_MIN_SPREAD = 0.1
#: The band: where the length-weighted string histogram exceeds this fraction of its peak.
BAND_LEVEL = 0.15
#: Gaps in it up to this fraction of the image's longer side are bridged (between strings).
BAND_GAP_FRAC = 0.05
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
#: Ridge wires (:func:`ridge_wires`): neighbours this many band widths away ...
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
#: Wire contrast (:func:`wire_strength`): the bump summed within this many local fret
#: spacings of the line, above the median gray within :data:`STRENGTH_BG` spacings.
STRENGTH_HALF = 0.15
STRENGTH_BG = 0.5
#: Profile wires (:func:`profile_wires`, tried where the wires above do not register):
#: a peak of the summed profile at least this many times its median (0: off).
PROFILE_Z = 4.0
#: The board's edges from the wires' extent (:func:`board_band`): searched this many band
#: widths beyond the band's edges, the rows where this share of the wires shows, from at
#: least this many wires (0: the band from the strings kept).
BOARD_SEARCH = 0.4
BOARD_LEVEL = 0.35
BOARD_MIN_WIRES = 3


def find_segments(gray) -> tuple:
    """LSD segments (N, 4) px (x0, y0, x1, y1) in the photo's pixels."""
    import cv2

    s = min(1.0, MAX_SIDE_PX / max(gray.shape))
    if max(gray.shape) < MIN_SIDE_PX:
        s = MIN_SIDE_PX / max(gray.shape)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_CUBIC
    g = cv2.resize(gray, None, fx=s, fy=s, interpolation=interp) if s != 1 else gray
    seg = cv2.createLineSegmentDetector().detect(g)[0]
    return (np.zeros((0, 4)) if seg is None else seg.reshape(-1, 4) / s), s


def neck_axes(seg, shape) -> tuple:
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


def string_convergence(seg, e, nrm, band, shape):
    """How the strings converge along the neck in the photo: a function ``(ua, ub) -> the
    band's width at ub over its width at ua`` (u along ``e``, px), or None where fewer than
    :data:`CONVERGENCE_MIN_SEGMENTS` string segments lie in the band or they do not spread
    across it (:data:`CONVERGENCE_MIN_SPREAD`: one or two strings seen).

    The strings of a neck are a pencil of lines through one point (their fan, and the
    perspective); a segment's slope across the band is then linear in where its string
    crosses a reference line, ``s = kappa w_ref + beta``, and the band's width grows as
    ``1 + kappa (u - u_ref)``. Fitted to the string segments (within
    :data:`STRING_MAX_DEG` of ``e``, at least :data:`STRING_MIN_FRAC` of the photo's longer
    side, inside the band) by length-weighted least squares, re-weighted (Cauchy, 3 MADs)
    against segments of other lines. It measures the perspective along the neck
    independently of the fret spacing (:func:`vpcalib.photos.neck_numbering.number_wires`).
    """
    d = seg[:, 2:] - seg[:, :2]
    L = np.hypot(d[:, 0], d[:, 1])
    along = d @ e
    mid = 0.5 * (seg[:, :2] + seg[:, 2:])
    wm, um = mid @ nrm, mid @ e
    st = ((np.abs(along) > math.cos(math.radians(STRING_MAX_DEG)) * L) & (L > STRING_MIN_FRAC * max(shape))
          & (wm > band[0]) & (wm < band[1]))
    if st.sum() < CONVERGENCE_MIN_SEGMENTS:
        return None
    slope = (d[st] @ nrm) / along[st]               # dw / du, whichever way a segment runs
    u_ref = float(np.average(um[st], weights=L[st]))
    A = np.stack([wm[st] - slope * (um[st] - u_ref), np.ones(int(st.sum()))], 1)
    if np.std(A[:, 0]) < CONVERGENCE_MIN_SPREAD * (band[1] - band[0]):
        return None             # one or two strings seen: their convergence is not measured
    wt = L[st]
    for _ in range(5):
        sol = np.linalg.lstsq(A * np.sqrt(wt)[:, None], slope * np.sqrt(wt), rcond=None)[0]
        r = slope - A @ sol
        wt = L[st] / (1.0 + (r / (3.0 * np.median(np.abs(r)) + 1e-12)) ** 2)
    kappa = float(sol[0])

    def width_ratio(ua: float, ub: float) -> float:
        return (1.0 + kappa * (ub - u_ref)) / max(1.0 + kappa * (ua - u_ref), 1e-9)

    return width_ratio


def skin_mask(image):
    """Skin-coloured pixels (H, W) bool (YCrCb box), or None for a gray photo."""
    import cv2

    if image.ndim != 3:
        return None
    ycc = cv2.cvtColor(image, cv2.COLOR_BGR2YCrCb)
    return (ycc[..., 1] > 135) & (ycc[..., 1] < 180) & (ycc[..., 2] > 85) & (ycc[..., 2] < 135)


def finger_edges(seg, skin, off_px: float) -> np.ndarray:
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


def lsd_wires(seg, e, nrm, band, skin=None) -> tuple:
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
    ok &= ~finger_edges(seg, skin, max(2.0, 0.02 * bw))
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


def _band_samples(gray, e, nrm, band):
    """The band resampled across the wires, for :func:`ridge_wires` and :func:`profile_wires`:
    returns ``(uu, bw, k, sample)``: the positions along the neck (px, 1 apart, the whole
    photo), the band width, the neighbour offset (:data:`RIDGE_OFF` band widths, px) and
    ``sample(tilt_rad) -> (40, len(uu)) float32``, 40 rows across the band along that tilt
    (-1e4 outside the photo)."""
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

    def sample(tilt):
        U = uu[None, :] + (ww[:, None] - wc) * math.tan(tilt)
        X = U[..., None] * e + ww[:, None, None] * nrm                  # (40, Nu, 2)
        return cv2.remap(g32, X[..., 0].astype(np.float32), X[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderValue=-1e4)

    return uu, bw, k, sample


def ridge_wires(gray, e, nrm, band, tilt_rad: float) -> tuple:
    """Wires found as thin bright ridges across the band (LSD misses wires broken into
    pieces shorter than it resolves): the band resampled along the wires' tilt, each
    sample a ridge when brighter than both neighbours :data:`RIDGE_OFF` band widths away
    by :data:`RIDGE_MIN_GRAY`; a wire is a column where at least :data:`RIDGE_SHARE` of the
    band is ridge (fingers hide the rest), a local maximum. Same outputs as :func:`lsd_wires`
    (support = that share x band width)."""
    uu, bw, k, sample = _band_samples(gray, e, nrm, band)
    w0, w1 = band
    wc = 0.5 * (w0 + w1)

    def profile(tilt, k=k, share=RIDGE_SHARE):
        t = math.tan(tilt)
        R = sample(tilt)
        inside = (R > -1e3)
        left, right = np.roll(R, k, 1), np.roll(R, -k, 1)
        ridge = (R - left > RIDGE_MIN_GRAY) & (R - right > RIDGE_MIN_GRAY) & inside & (left > -1e3) & (right > -1e3)
        f = ridge.mean(0)
        f = np.maximum(f, np.maximum(np.roll(f, 1), np.roll(f, -1)))    # a wire a pixel off its column
        # local maxima over +-k columns (the window clipped at the ends)
        fmax = np.lib.stride_tricks.sliding_window_view(np.pad(f, k, constant_values=-1.0), 2 * k + 1).max(1)
        peaks = [int(i) for i in np.nonzero((f >= share) & (f == fmax))[0]]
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


def merge_wires(a: tuple, b: tuple, bw: float) -> tuple:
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


def wire_strength(gray, lines, e, spacing_px) -> np.ndarray:
    """(K,) each wire line's contrast: the gray profile along the neck (median over 30
    points across the band, sampled along the line itself), its bright bump within
    :data:`STRENGTH_HALF` of the local fret spacing ``spacing_px`` (K,) summed above the
    profile's median within :data:`STRENGTH_BG` spacings, gray levels x spacings. A nut is
    a wide bright bar: its bump is several times a fret wire's (the cue that tells a real
    nut from a wire taken for it)."""
    import cv2

    lines = np.asarray(lines, float).reshape(-1, 2, 2)
    if not len(lines):
        return np.zeros(0)
    sp = np.asarray(spacing_px, float).reshape(-1)
    t = np.linspace(0.05, 0.95, 30)
    off = np.linspace(-STRENGTH_BG, STRENGTH_BG, 81)
    a, b = lines[:, 0], lines[:, 1]
    P = a[:, None] + t[None, :, None] * (b - a)[:, None]                             # (K, 30, 2)
    X = P[:, :, None, :] + (off[None, :] * sp[:, None])[:, None, :, None] * e        # (K, 30, 81, 2)
    X = X.reshape(-1, len(off), 2).astype(np.float32)
    R = cv2.remap(gray.astype(np.float32), X[..., 0], X[..., 1], cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE)
    p = np.median(R.reshape(len(lines), len(t), len(off)), 1)                        # (K, 81)
    bg = np.median(p, 1, keepdims=True)
    m = np.abs(off) <= STRENGTH_HALF
    return np.clip(p[:, m] - bg, 0, None).sum(1) * float(off[1] - off[0])


def profile_wires(gray, e, nrm, band, tilt_rad: float) -> tuple:
    """Wires from the profile along the strings summed across them (fingers break a wire
    into pieces too short for LSD and for :func:`ridge_wires`' share of the band): the
    band resampled along the wires' tilt in 40 rows, each row's bright excess over the
    brighter of its neighbours :data:`RIDGE_OFF` band widths away (clipped at 0), averaged
    across the rows; a wire is a local maximum over +-that offset at least
    :data:`PROFILE_Z` x the profile's median. Same outputs as :func:`lsd_wires` (support:
    the share of rows where the excess is over :data:`RIDGE_MIN_GRAY`, x band width, so
    the nut's full-width check is unchanged)."""
    uu, bw, k, sample = _band_samples(gray, e, nrm, band)
    w0, w1 = band
    wc = 0.5 * (w0 + w1)
    t = math.tan(tilt_rad)
    R = sample(tilt_rad)
    left, right = np.roll(R, k, 1), np.roll(R, -k, 1)
    ok = (R > -1e3) & (left > -1e3) & (right > -1e3)
    ex = np.where(ok, R - np.maximum(left, right), 0.0)
    f = np.clip(ex, 0, None).mean(0)
    share = ((ex > RIDGE_MIN_GRAY) & ok).mean(0)
    inside = ok.any(0)
    if not inside.any():
        return np.zeros(0), np.zeros(0), np.zeros((0, 2, 2))
    level = PROFILE_Z * max(float(np.median(f[inside])), 0.25)
    fmax = np.lib.stride_tricks.sliding_window_view(np.pad(f, k, constant_values=-1.0), 2 * k + 1).max(1)
    peaks = np.nonzero((f >= level) & (f == fmax) & inside)[0]
    us, sup, lines = [], [], []
    for i in peaks:
        if us and uu[i] - us[-1] < WIRE_MERGE * bw:
            continue
        us.append(float(uu[i]))
        sup.append(float(share[max(0, i - 1): i + 2].max()) * bw)
        lines.append([(uu[i] + (wv - wc) * t) * e + wv * nrm for wv in (w0, w1)])
    return np.asarray(us), np.asarray(sup), np.asarray(lines, float).reshape(-1, 2, 2)


def board_band(gray, e, nrm, band, u_wires, tilt_rad: float) -> tuple:
    """The fretboard's edges across the strings, (w0, w1) px, from the fret wires' extent:
    the band from the strings (:func:`neck_axes`) can take in a hand above the neck or a
    binding beside it, and its width is the board's in the nut's full-width check and the
    board's aspect. Along each wire ``u_wires`` (K,) (at the band's centre line, along
    ``tilt_rad``), from :data:`BOARD_SEARCH` band widths beyond either edge, a sample is
    wire where it is brighter than both neighbours :data:`RIDGE_OFF` band widths away along
    the neck by :data:`RIDGE_MIN_GRAY`; the board is the run of rows around the band's
    centre where at least :data:`BOARD_LEVEL` of the wires are (fingers hide the rest).
    Fewer than :data:`BOARD_MIN_WIRES` wires, or a run under half the band: ``band``
    unchanged."""
    import cv2

    u_wires = np.asarray(u_wires, float)
    w0, w1 = band
    bw = w1 - w0
    if len(u_wires) < BOARD_MIN_WIRES:
        return band
    wc = 0.5 * (w0 + w1)
    t = math.tan(tilt_rad)
    ww = np.linspace(w0 - BOARD_SEARCH * bw, w1 + BOARD_SEARCH * bw, 121)
    k = max(2, int(round(RIDGE_OFF * bw)))
    du = np.array([-1.0, 0.0, 1.0, -k, k])
    U = u_wires[:, None, None] + (ww[None, :, None] - wc) * t + du[None, None, :]   # (K, 121, 5)
    X = U[..., None] * e + ww[None, :, None, None] * nrm
    X = X.reshape(-1, len(du), 2).astype(np.float32)
    R = cv2.remap(gray.astype(np.float32), X[..., 0], X[..., 1], cv2.INTER_LINEAR,
                  borderValue=-1e4).reshape(len(u_wires), len(ww), len(du))
    v = R[..., :3].max(-1)
    ridge = (v - R[..., 3] > RIDGE_MIN_GRAY) & (v - R[..., 4] > RIDGE_MIN_GRAY) & (R.min(-1) > -1e3)
    f = np.convolve(ridge.mean(0), np.ones(5) / 5, mode="same")
    on = f >= BOARD_LEVEL
    c = int(np.argmin(np.abs(ww - wc)))
    if not on[c]:
        return band
    lo = hi = c
    while lo > 0 and on[lo - 1]:
        lo -= 1
    while hi < len(ww) - 1 and on[hi + 1]:
        hi += 1
    b0, b1 = float(ww[lo]), float(ww[hi])
    if b1 - b0 < 0.5 * bw:
        return band
    return b0, b1
