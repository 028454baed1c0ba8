"""Fret numbers for the wires found (:mod:`vpcalib.photos.neck_wires`), or a refusal.

The hard part of registering a neck with no marks: fret positions
x_n = L (1 - 2^(-n/12)) seen through a 1-D projective map fix the wires' spacing
*pattern* but not which wire is fret 1, the pattern being self-similar.
:func:`relative_numbers` runs RANSAC over triples of wires for the 1-D projective map
from relative fret numbers; :func:`number_wires` then needs the **nut**: the wire at
the wide end counts as the nut only when it spans the band (:data:`NUT_SUPPORT`; a nut
is not hidden under fingers), the photo shows :data:`NUT_MARGIN` of a fret spacing
beyond it with no wire there (the headstock), at most one wire is skipped anywhere
(:data:`MAX_GAP`, :data:`MAX_SKIPPED`; wire 1 may be the one), the board's width over the
fret spacing (about 1.2 at fret 1, 2.9 at fret 12) agrees with the numbering
(:data:`ASPECT_TOL`; the band not narrower than the board, :data:`ASPECT_MIN`; and grows
along it: :data:`ASPECT_MIN_SLOPE`), and the perspective must neither magnify the body
end (:data:`MAX_SCALE_RATIO`: a backwards read needs that to undo the shrinking
spacing; more where the headstock shows beyond the nut, :data:`HEADSTOCK_SP`) nor shrink
it much (:data:`MIN_SCALE_RATIO`: a numbering a fret too high needs that), and the nut
candidate must stand out from the wires (:data:`NUT_CONTRAST`: with the nut and wire 1
hidden, a clean wire 2 passes every geometric check) and no wire from it
(:data:`NUT_OUTSHONE`: that wire may be the nut, the neck read backwards). Where the
strings' convergence is measured (``widths``), the board's width growth it implies must not
exceed what the strings show (:data:`PERSPECTIVE_REFUSE`), and a scale ratio beyond the
limits above is read where they agree (:data:`PERSPECTIVE_TOL`), as are three wires
(:data:`MIN_WIRES_CONFIRMED`; four otherwise, :data:`MIN_WIRES`). Otherwise
:class:`InputError` with the reason: a shifted numbering would put
every finger on the wrong fret, and a refusal is better than a wrong "ok".
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.neck_wires import NUT_SUPPORT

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
#: ... and at most this many wires skipped in all: with a skip allowed at every wire, the
#: wires read at twice their spacing fit the pattern too (image21 turned 90 deg,
#: scripts/neck_transforms.py: every other fret number skipped, frets 1-4 spacings off).
#: Every right read of the 60 photos and of their transformed copies skips at most one.
MAX_SKIPPED = 1
#: Fewest numbered wires (nut included) for a registration.
MIN_WIRES = 4
#: ... and where the strings' convergence confirms the numbering's perspective (the test of
#: :data:`PERSPECTIVE_TOL`, not a level of its own): three wires (the nut and two, or the nut,
#: one and the third with the second hidden) fit a 1-D projective map exactly, so their spacing
#: checks nothing, and the strings stand in for the fourth wire. A close-up of the first frets
#: shows no more (the nut and two or three wires, the others under the hand). Tried only where
#: no numbering of :data:`MIN_WIRES` passes (``neck_detect``). On the 60 real photos and their
#: copies (scripts/neck_transforms.py): right 201 -> 205 (image123 as it is, darkened, turned
#: 90 deg; image54 at JPEG 70; |misfit| 0.05-0.08), wrong 4 -> 4. Three wires accepted
#: everywhere without the strings' test instead: 204 right, 6 wrong (image69 darkened, image165
#: at gamma 1.6: three-wire reads two or more frets off, misfits 0.136 and -0.194).
MIN_WIRES_CONFIRMED = 3
#: At least this fraction of the wires from the nut to the last one numbered must be found.
#: (With :data:`MAX_SKIPPED` and :data:`MIN_WIRES` every numbering it refuses is refused
#: anyway; it is kept for its message, "only 4 of wires 0..6 found".)
MIN_PRESENT = 0.6
#: The photo's board width / fret spacing must be within this factor of the numbering's.
ASPECT_TOL = 1.45
#: ... and not below this on the narrow side: a band narrower than the board the numbering
#: implies does not span the strings, and the strings fitted to it come out a string or two
#: off (on the photos transformed by scripts/neck_transforms.py, even-numbered photos: reads
#: with the strings off at 0.72-0.79, right reads at 0.88 and up, chosen between; on the odd
#: ones, held out, it refuses image3 darkened, 0.82, a string off, and no right read; the 60
#: photos as they are: 0.96 and up).
ASPECT_MIN = 0.85
#: ... and, where the numbered wires span this much of its log, grow with it at least
#: this slope (log measured vs log model; 1 = exactly, -1 = the neck read backwards; 0.5 the
#: midpoint between no growth and the model's).
ASPECT_MIN_RANGE = 0.12
ASPECT_MIN_SLOPE = 0.5
#: Largest scale ratio (px/mm at the last numbered wire over px/mm at the nut) accepted
#: (chosen on the even-numbered real photos; the odd ones validate it).
MAX_SCALE_RATIO = 1.075
#: ... unless the photo shows this many fret-1 spacings beyond the nut with no wire there (the
#: headstock: a backwards read's "nut" is a fret wire with the board going on beyond it); a
#: neck coming towards the camera (the body end magnified) is then read up to
#: 2^(n/12) over n frets, and the aspect's slope (:data:`ASPECT_MIN_SLOPE`) not checked
#: (:func:`_number_from`).
HEADSTOCK_SP = 1.0
#: A scale ratio outside the limits (:data:`MIN_SCALE_RATIO` up to the largest accepted) is
#: read where the strings' convergence in the photo
#: (:func:`vpcalib.photos.neck_wires.string_convergence`) shows the same perspective: the band's
#: width from the first numbered wire to the last within this of what the numbering implies
#: (log; 0: never). On the 60 real photos with the marked wires' numbering, where the marks
#: number every wire: |misfit| within 0.08 on 40 of 46 (scripts/neck_convergence.py).
PERSPECTIVE_TOL = 0.1
#: A numbering whose perspective the strings contradict, showing less magnification of the
#: body end than it implies by more than this (log), is refused: the wrong reads of the
#: benchmark (scripts/neck_transforms.py) where the nut candidate was a wire or the neck read
#: backwards need the body end magnified. Chosen on the even-numbered photos: right reads at
#: -0.14 and up, wrong ones at -0.29 and -0.32 (image96 darkened, image150 gamma); the odd
#: ones validate it (right reads -0.08 and up, the wrong image111 gamma at -0.68). Not
#: two-sided: a right read showed +0.28 (image168: few string segments). (0: never refused.)
PERSPECTIVE_REFUSE = -0.2
#: ... and the scale ratio within this factor of 1 (a neck seen nearly end on is not read; the
#: largest of the 60 real photos by their marks: 1.88, image36).
PERSPECTIVE_MAX_RATIO = 2.0
#: Smallest scale ratio accepted: a numbering a fret too high (wire 1 hidden, a finger's edge
#: taken for it) needs the perspective to shrink the body end to explain the spacing. On
#: the even-numbered photos right reads had 0.75-1.04, the one such wrong read 0.58; the
#: odd ones validate it (right reads 0.70-1.04).
MIN_SCALE_RATIO = 0.65
#: The nut candidate's contrast (:func:`vpcalib.photos.neck_wires.wire_strength`) over the
#: median of the other numbered wires', at least: a nut is a wide bright bar, and with the
#: nut and wire 1 out of view or hidden a clean wire 2 is otherwise taken for it (every fret
#: one low). Chosen just below the even-numbered photos' right reads (1.29-21); on the odd
#: ones right reads had 1.42-7.2 and one 0.77 (image99, refused). With the nut (or the nut and
#: wire 1) dropped from the wires found, 13 of 52 such tries read wrong from the geometry
#: alone, 5 with this check (scripts/bench_neck.py --gap).
NUT_CONTRAST = 1.25
#: A numbered wire whose contrast is this many times the nut candidate's refuses the
#: numbering: the nut is the line that stands out, so that wire is likelier the nut and the
#: neck read backwards. On the photos transformed by scripts/neck_transforms.py,
#: even-numbered photos: right reads at most 1.55x, the backwards reads (image162 brightened,
#: turned 90 deg, upscaled) 2.7-4.5x, chosen between; odd ones, held out: right reads at most
#: 1.30x.
NUT_OUTSHONE = 2.0


def fit_1d(X, U):
    """u = (a X + b) / (c X + 1), least squares; (a, b, c)."""
    A = np.column_stack([X, np.ones_like(X), -U * X])
    return np.linalg.lstsq(A, U, rcond=None)[0]


def pred_1d(sol, X):
    a, b, c = sol
    return (a * X + b) / (c * X + 1.0)


def relative_numbers(u, neck: NeckGeometry, flip: bool) -> tuple:
    """Relative fret numbers of the wires at ``u`` (sorted ascending), the nut taken at the
    low-u end (``flip`` False) or the high-u end: (rel (K,) int, -99 = not on the map; flip),
    or None.

    RANSAC, exhaustively: every triple of wires (i < j < k, at most 3 apart in the sorted
    list) taken as frets (5, 5 + g1, 5 + g1 + g2), g1, g2 in 1..3, fixes a 1-D projective
    map; a wire is on it within :data:`WIRE_TOL` of a local fret spacing, one wire per fret
    number (the nearer); the map with the most wires on it wins (ties: the smaller summed
    misfit, then the first). All hypotheses are solved at once (3x3 systems)."""
    n = len(u)
    rng = np.arange(-2, 23)
    uu = -u[::-1] if flip else u           # after the flip, u grows towards the body
    hyp = [(i, j, k, g1, g2) for i in range(n - 2) for j in range(i + 1, min(i + 4, n - 1))
           for k in range(j + 1, min(j + 4, n)) for g1 in (1, 2, 3) for g2 in (1, 2, 3)]
    if not hyp:
        return None
    H = np.array(hyp)
    X = neck.fret_x(np.stack([np.full(len(H), 5.0), 5.0 + H[:, 3], 5.0 + H[:, 3] + H[:, 4]], 1))
    Ut = uu[H[:, :3]]                                               # (M, 3)
    # u = (a X + b) / (c X + 1)  <=>  a X + b - c U X = U
    A = np.stack([X, np.ones_like(X), -Ut * X], -1)                 # (M, 3, 3)
    good = np.abs(np.linalg.det(A)) > 1e-12
    sol = np.zeros((len(H), 3))
    sol[good] = np.linalg.solve(A[good], Ut[good][..., None])[..., 0]
    xf = np.asarray(neck.fret_x(rng + 5.0), float)
    P = (sol[:, :1] * xf + sol[:, 1:2]) / (sol[:, 2:3] * xf + 1.0)   # (M, 25)
    good &= np.all(np.diff(P, axis=1) > 0, axis=1)
    if not good.any():
        return None
    P = P[good]
    sp = np.gradient(P, axis=1)
    dist = np.abs(uu[None, :, None] - P[:, None, :])                # (M, n, 25)
    jm = np.argmin(dist, 2)                                         # (M, n)
    m = np.arange(len(P))[:, None]
    dm = np.take_along_axis(dist, jm[..., None], 2)[..., 0]
    spj = sp[m, jm]
    ok = dm < WIRE_TOL * spj
    # one wire per fret number: of two taking the same, the nearer
    near = np.full(P.shape, np.inf)
    np.minimum.at(near, (np.broadcast_to(m, jm.shape), jm), np.where(ok, dm, np.inf))
    ok &= dm <= near[m, jm]
    score = ok.sum(1) - 1e-3 * np.where(ok, dm / spj, 0.0).sum(1)
    b = int(np.argmax(score))
    rel = np.where(ok[b], rng[jm[b]], -99)
    if flip:
        rel = rel[::-1]
    return rel, flip


def number_wires(u, sup, lines, bw, neck: NeckGeometry, flip: bool, e, shape, strength=None,
                 first: int | None = None, widths=None, min_wires: int = MIN_WIRES) -> tuple:
    """({fret number: wire line (2, 2)}, u of the numbered wires) with the nut at one end
    (``flip``), or raise InputError (module doc, step 5). ``strength``: a function
    (lines (M, 2, 2), local fret spacings (M,) px) -> (M,) contrast
    (:func:`vpcalib.photos.neck_wires.wire_strength` on the photo); the nut candidate's must
    be :data:`NUT_CONTRAST` x the other numbered wires' median (None: not checked).
    ``first``: the fret number of the wire at the wide end, where the inlay dots tell it
    (:mod:`vpcalib.photos.neck_inlays`): the nut's checks are then skipped, and the gaps,
    the wires present, the scale ratio and the board's aspect checked from that wire.
    ``widths``: a function (ua, ub) -> the band's width at ub over that at ua in the photo
    (:func:`vpcalib.photos.neck_wires.string_convergence`), or None: where it confirms the
    numbering's perspective, a scale ratio beyond the limits is accepted
    (:data:`PERSPECTIVE_TOL`). ``min_wires``: the fewest numbered wires, :data:`MIN_WIRES`, or
    :data:`MIN_WIRES_CONFIRMED` (fewer than :data:`MIN_WIRES` then only where the strings
    confirm the perspective)."""
    num = relative_numbers(u, neck, flip)
    if num is None or int((num[0] > -99).sum()) < min_wires:
        raise InputError("the wires found do not follow the fret spacing of the neck")
    rel, _ = num
    on = rel > -99
    r0 = int(rel[on].min())
    k0 = int(np.nonzero(rel == r0)[0][0])
    if first is not None:
        return _number_from(u, rel, lines, bw, neck, flip, e, r0 - int(first), widths=widths, min_wires=min_wires)

    if sup[k0] < NUT_SUPPORT * bw:
        raise InputError(f"the nut is not seen (the line at the wide end of the fret pattern spans "
                         f"{sup[k0] / bw:.2f} of the board, a nut {NUT_SUPPORT}): fret numbering ambiguous")
    U = u[on]
    R = rel[on].astype(float) - r0
    sgn = -1.0 if flip else 1.0
    sol = fit_1d(neck.fret_x(R), sgn * U)
    u_at = lambda x: sgn * float(pred_1d(sol, np.array([x], float))[0])  # noqa: E731
    sp1 = abs(u_at(-float(neck.fret_x(1))) - u[k0])        # a fret-1 spacing behind the nut, px
    corners = np.array([[0, 0], [shape[1], 0], [0, shape[0]], [shape[1], shape[0]]], float)
    cu = corners @ e
    beyond = u[k0] - sgn * NUT_MARGIN * sp1
    if not (cu.min() < beyond < cu.max()):
        raise InputError("the nut candidate is at the photo's edge (the headstock is not in view): fret "
                         "numbering ambiguous")
    if np.any((sgn * (u[k0] - u) > 0.3 * sp1) & (sgn * (u[k0] - u) < 1.3 * sp1)):
        raise InputError("a wire beyond the nut candidate: fret numbering ambiguous")
    # the headstock in view: the photo beyond the nut, in fret-1 spacings, along the band's centre
    c0, d = np.mean(lines[k0], axis=0), -sgn * np.asarray(e, float)
    ts = [(lim - c0[ax]) / d[ax] for ax in (0, 1) for lim in (0.0, shape[1 - ax]) if abs(d[ax]) > 1e-9]
    headstock = min(t for t in ts if t > 0) / sp1 if any(t > 0 for t in ts) else 0.0
    wires, U, checks = _number_from(u, rel, lines, bw, neck, flip, e, r0, headstock >= HEADSTOCK_SP, widths,
                                    min_wires)
    checks["headstock_sp"] = round(float(headstock), 2)
    ns = sorted(wires)
    nut_contrast = None
    if strength is not None:
        # each wire's local spacing: to the next numbered wire (the last: to the one before)
        um = np.array([float(np.mean(lines_u(wires[n], e))) for n in ns])
        j = np.minimum(np.arange(len(ns)) + 1, len(ns) - 1)
        sp_n = np.abs(um[j] - um[j - 1]) / (np.array(ns)[j] - np.array(ns)[j - 1])
        st = strength(np.array([wires[n] for n in ns]), np.array(sp_n))
        nut_contrast = float(st[0]) / max(float(np.median(st[1:])), 1e-6)
        if nut_contrast < NUT_CONTRAST:
            raise InputError(f"the nut candidate stands out {nut_contrast:.2f}x the wires' contrast (a nut "
                             f"{NUT_CONTRAST}x): it may be a fret wire, fret numbering ambiguous")
        outshone = float(np.max(st[1:])) / max(float(st[0]), 1e-6)
        if outshone >= NUT_OUTSHONE:
            raise InputError(f"a numbered wire stands out {outshone:.2f}x the nut candidate's contrast: it may be "
                             "the nut (the neck read backwards), fret numbering ambiguous")
    checks["nut_contrast"] = None if nut_contrast is None else round(nut_contrast, 2)
    return wires, U, checks


def _number_from(u, rel, lines, bw, neck: NeckGeometry, flip: bool, e, r0: int,
                 headstock: bool = False, widths=None, min_wires: int = MIN_WIRES) -> tuple:
    """The checks of :func:`number_wires` that do not need the nut, the wires numbered
    ``rel - r0``: the run of wires, the wires present, the gaps, the scale ratio and the
    board's aspect; (wires, U, checks) or raise InputError."""
    on = rel > -99
    U = u[on]
    sgn = -1.0 if flip else 1.0
    wires = {int(rel[k] - r0): lines[k] for k in range(len(u)) if rel[k] > -99}
    # the run from the nut: wires past a gap of more than one missing wire are not numbered
    # (hidden under the hand, or lines off the board that fit the pattern by chance)
    ns = sorted(wires)
    cut = next((i for i in range(1, len(ns)) if ns[i] - ns[i - 1] > MAX_GAP), len(ns))
    wires = {n: wires[n] for n in ns[:cut]}
    if len(wires) < min_wires:
        raise InputError(f"{len(wires)} wires in a run from the nut; need {min_wires}")
    if len(wires) < MIN_PRESENT * (max(wires) - min(wires) + 1):
        raise InputError(f"only {len(wires)} of wires {min(wires)}..{max(wires)} found: fret pattern ambiguous")
    ns = sorted(wires)
    if (WIRE1_REQUIRED and 1 not in wires) or min(ns[1:]) - ns[0] > MAX_GAP or max(np.diff(ns)) > MAX_GAP:
        raise InputError("wire 1 missing or wires skipped in the fret pattern: fret numbering ambiguous")
    skipped = int(ns[-1] - ns[0] + 1 - len(ns))
    if skipped > MAX_SKIPPED:
        raise InputError(f"{skipped} wires skipped in the fret pattern (at most {MAX_SKIPPED}): it may be read at "
                         "twice its spacing, fret numbering ambiguous")
    # perspective along the neck: the scale (px per mm) at the last wire over that at the nut.
    # A backwards read takes the narrow end's small spacings for the nut's wide ones, so it
    # needs the perspective to magnify the far end to explain them (scale ratio well above 1);
    # on the even-numbered real photos right reads had 0.91-1.04, backwards 1.11-1.47
    ns = sorted(wires)
    uu = np.array([float(np.mean(lines_u(wires[k], e))) for k in ns])
    a_, b_, c_ = fit_1d(neck.fret_x(np.array(ns, float)), sgn * uu)
    # (from the first wire numbered: the nut's, or where the dots number the wires, the
    # first wire's; the map extrapolated to a nut out of view is ill-conditioned)
    x0, x1 = float(neck.fret_x(ns[0])), float(neck.fret_x(max(ns)))
    scale_ratio = ((c_ * x0 + 1.0) / (c_ * x1 + 1.0)) ** 2
    # the same perspective seen in the strings: across the neck the scale goes as 1 / (c x + 1)
    # (the depth), so the board's width in the photo from the first wire to the last grows by
    # its own growth times the square root of the scale ratio
    width_misfit = None
    if widths is not None:
        pred = float(neck.half_width(x1) / neck.half_width(x0)) * float(np.sqrt(scale_ratio))
        meas = widths(float(uu[0]), float(uu[-1]))
        width_misfit = float(np.log(max(meas, 1e-6) / pred))
    confirmed = (width_misfit is not None and abs(width_misfit) <= PERSPECTIVE_TOL
                 and 1.0 / PERSPECTIVE_MAX_RATIO <= scale_ratio <= PERSPECTIVE_MAX_RATIO)
    if len(wires) < MIN_WIRES and not confirmed:
        raise InputError(f"{len(wires)} wires in a run from the nut and the strings do not confirm their "
                         f"perspective: need {MIN_WIRES}")
    if width_misfit is not None and PERSPECTIVE_REFUSE < 0 and width_misfit < PERSPECTIVE_REFUSE:
        raise InputError(f"this numbering needs the body end magnified more than the strings show (the board's "
                         f"width {np.exp(width_misfit):.2f}x what it implies): fret numbering ambiguous")
    if scale_ratio < MIN_SCALE_RATIO and not confirmed:
        raise InputError(f"this numbering needs the body end shrunk to {scale_ratio:.2f}x: the wires may be "
                         "numbered a fret off")
    # with the headstock seen beyond the nut, a neck coming towards the camera: up to the
    # midpoint (in log) between no perspective and what a backwards read of a neck seen
    # square on needs over the same frets, 2^(2 n / 12) (the spacing grows 2^(1/12) a fret)
    max_ratio = max(MAX_SCALE_RATIO, 2.0 ** ((max(ns) - ns[0]) / 12.0)) if headstock else MAX_SCALE_RATIO
    if not scale_ratio <= max_ratio and not confirmed:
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
    # (with one band width for the whole board the slope measures the spacings' perspective,
    # as the scale ratio does: not checked again where the headstock let a magnified body end in)
    if len(lm) >= 3 and np.ptp(lm) > ASPECT_MIN_RANGE and scale_ratio <= MAX_SCALE_RATIO:
        slope = float(np.polyfit(lm, np.log(np.array(ratio) * np.array(models)), 1)[0])
        if slope < ASPECT_MIN_SLOPE:
            raise InputError(f"the board's width over the fret spacing changes along the neck against this "
                             f"numbering (slope {slope:.2f}): fret numbering ambiguous")
    if ratio and not (1.0 / ASPECT_TOL <= float(np.median(ratio)) <= ASPECT_TOL):
        raise InputError(f"the board's width over the fret spacing is {np.median(ratio):.2f} x that of this "
                         "numbering: fret numbering ambiguous")
    if ratio and float(np.median(ratio)) < ASPECT_MIN:
        raise InputError(f"the band is {np.median(ratio):.2f} x the board's width this numbering implies "
                         f"(at least {ASPECT_MIN}): it does not span the strings, string numbering ambiguous")
    checks = {"scale_ratio": round(float(scale_ratio), 3),
              "width_misfit": None if width_misfit is None else round(width_misfit, 3),
              "aspect": round(float(np.median(ratio)), 3) if ratio else None}
    return wires, U, checks


def lines_u(line, e) -> np.ndarray:
    """u (along the neck) of a wire line's two end points."""
    return np.asarray(line) @ e
