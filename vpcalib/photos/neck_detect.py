"""Neck registration with no marks: fret wires and strings found by line detection.

A photo with neither ArUco strips nor marked points is registered from its
own lines (:func:`register_lines`), on the photo scaled to at most
:data:`WORK_SIDE_PX` (the result in the full photo's pixels):

1. **Lines** (:mod:`vpcalib.photos.neck_wires`): LSD segments, the strings'
   direction, the fretboard band, the fret wires across it (LSD and a ridge
   profile), the nut; where their numbering fails, the wires from the profile
   along the strings summed across them added between those found, and the
   numbering tried again (the first pass's reason kept when it fails too); where the
   photo still does not register, everything from the wires on tried again on the
   board's edges from the wires' extent (:func:`~vpcalib.photos.neck_wires.board_band`;
   refused there where the strings come out a string over).
2. **Numbering** (:mod:`vpcalib.photos.neck_numbering`): the wires' fret
   numbers from the fret spacing through a 1-D projective map, the nut seen,
   and the checks that refuse a numbering that could be a fret off or
   backwards; both ends of the pattern are tried, and a photo where both pass
   is refused. At least four wires; where no turn of the photo (below) numbers four,
   three, read only where the strings' convergence confirms their perspective
   (:data:`~vpcalib.photos.neck_numbering.MIN_WIRES_CONFIRMED`). (With :data:`DOTS` on, where neither end numbers from the nut, the
   inlay dots may: :func:`_number_by_dots`.)
3. **Homography** (here): each numbered wire's line meets the band's two
   edges, taken as the fretboard edges (:meth:`NeckGeometry.half_width`); then
   refitted to the strings seen in the photo, the band's offset across the
   board checked one string either way (:data:`STRING_MARGIN`). The **bass
   side** (6th string) is the side away from the fretting hand: where the hand's
   landmarks are given (``hand_px``), its knuckles beside the band mark the treble
   side (:data:`HAND_SIDE_BANDS`); else skin-coloured pixels (YCrCb) beside the
   band do, where the palm is, refused when the two sides do not differ by
   :data:`SKIN_RATIO`.

The steps' thresholds were chosen on photos with the strings across the frame and the
nut on the right (a right-handed guitar seen from the front). A photo whose strings run
up and down is turned a quarter turn first, and a photo that does not register as it
lies is tried again turned half a turn (:data:`TURNS`), pixel for pixel, the
registration mapped back.

Every step that cannot decide raises :class:`InputError` with a one-line reason.
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.photos.detector import quarter_turn_variant
from vpcalib.photos.neck_inlays import dot_shifts, space_dots
from vpcalib.photos.neck_lines import MIN_STRING_POINTS, nut_spacing_px, string_points
from vpcalib.photos.neck_numbering import (
    MIN_WIRES,
    MIN_WIRES_CONFIRMED,
    fit_1d,
    number_wires,
    pred_1d,
    relative_numbers,
)
from vpcalib.photos.neck_pose import (
    NeckPoseResult,
    Registration,
    neck_point_mm,
    register_points,
)
from vpcalib.photos.neck_wires import (
    BOARD_MIN_WIRES,
    PROFILE_Z,
    RIDGE_SHARE,
    board_band,
    find_segments,
    lsd_wires,
    merge_wires,
    neck_axes,
    profile_wires,
    ridge_wires,
    skin_mask,
    string_convergence,
    wire_strength,
)

#: Everything runs on the photo scaled to at most this side, px (the registration is
#: returned in the full photo's pixels): the 4000 px photos took 1.4 s, and the ridge
#: profile and string search cost with the area. 1200 keeps every registration of the
#: 60 real photos as it was (1000 turned one 1280 px photo into a wrong read: refused
#: before, registered a fret off; the margins there are thin).
WORK_SIDE_PX = 1200
#: The coarse fit (wires x band edges) is refused above this fraction of the image diagonal, RMS;
#: the strings found in the photo must then confirm it (refine_with_strings).
COARSE_DIAG_FRAC = 0.03
#: Each string's support along the registration, over the mean, at least (the weakest string).
MIN_STRING_SHARE = 0.3
#: The best string shift's weakest-string share must beat the runner-up's by this much: on
#: the even-numbered photos the reads with the strings one or two off won by 0.06 and 0.10,
#: the right ones by 0.16 or more; the odd ones validate it.
STRING_MARGIN = 0.13
#: A string one spacing beyond either outer string (where the board has none) supported this
#: much of the six strings' mean support, at least, refuses the fit: the six strings fitted are
#: then likely a string over (the outer string left out is seen as a "seventh"). Chosen on the
#: transformed copies of the 60 photos (scripts/neck_transforms.py; in-sample: the even-numbered
#: photos alone did not decide it, their wrong reads lie elsewhere): the strings-shifted reads
#: it catches had 1.2-1.8, the right reads at most 0.79 but one (image45 re-saved at JPEG 70,
#: 1.45, its strings 0.43 of a spacing off; searched 0.4 spacings wide then, now within
#: :data:`SEVENTH_REACH`: the same reads refused). 1, "as well supported as the mean string",
#: is the natural level, not a tuned one.
SEVENTH_STRING = 1.0
#: How far from one spacing beyond the outer string the seventh is looked for, string spacings.
SEVENTH_REACH = 0.2
#: The strings' spacing at the nut, px of the working image, at least: closer strings cannot be
#: told apart by the string search (a top-hat of at least 3 px, candidates within 0.4 of a
#: spacing). On the photos halved (scripts/neck_transforms.py) the even-numbered photos'
#: reads had the strings two off at 5.5 px and right at 6.5 px and up (at full size 8.1 px and
#: up); on the odd ones it refuses a read two strings off (5.1 px) and a right one (5.0 px).
MIN_STRING_SPACING_PX = 6.0
#: Skin fraction on the hand's side over the other side, at least. (A weaker skin cue
#: confirmed by the wound strings' brightness was tried: on the even-numbered photos it
#: confirmed a wrong side and refused a right one: the strings' brightness says nothing.)
SKIN_RATIO = 1.5
#: A hand's knuckles (MCP landmarks) on this neck lie beside the band: their median this
#: many band widths from its centre line, at least and at most. There the hand, not the
#: skin beside the band, tells the treble side (the palm's side). On the 60 real guitar
#: photos (29 with a hand found and a band): 0.96-2.4 band widths, always on the skin's
#: side where the skin told one; one hand 8.8 band widths away, on another band.
HAND_SIDE_BANDS = (0.5, 3.0)
#: Landmarks of the knuckles: index, middle, ring, little MCP.
_KNUCKLES = (5, 9, 13, 17)
#: The board's edges from the wires (:func:`vpcalib.photos.neck_wires.board_band`) are tried
#: where the band from the strings does not register, when an edge moves by this many band widths.
BOARD_MIN_MOVE = 0.05
#: Number the wires by the inlay dots where the nut cannot (False: off).
DOTS = False
#: Turn the photo so its strings run across it, and try it turned half a turn where it does
#: not register as it lies (False: the photo only as it is). Line detection is not
#: turn-invariant (LSD, the profiles across the band), and its thresholds were chosen on photos
#: with the strings across and the nut on the right. On the 60 real photos turned 90 / 180
#: degrees (scripts/neck_transforms.py) right registrations went 16 / 14 -> 26 / 25 (as they
#: are: 24 -> 26); over the benchmark's 9 transforms 151 -> 191 right, 8 -> 9 wrong
#: (docs/neck.md, "Round 10"). No threshold was changed for it.
TURNS = True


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


#: The reason code (``InputError.reason``, ``NeckPoseResult.reason``) of :func:`register_lines`'s
#: refusals for the treble side alone (the skin beside the band unclear, or a gray photo), which
#: the hand's landmarks (``hand_px``) may lift.
HAND_SIDE = "hand_side"


def _hand_side(hand_px, nrm, band) -> int:
    """+1 / -1: the side of the band (along ``nrm``) the hand's knuckles lie on; 0 when no
    hand is given or its knuckles do not lie beside the band (:data:`HAND_SIDE_BANDS`)."""
    if hand_px is None:
        return 0
    k = np.asarray(hand_px, float).reshape(-1, 2)[list(_KNUCKLES)]
    k = k[np.all(np.isfinite(k), axis=1)]
    if len(k) < 2:
        return 0
    m = (float(np.median(k @ nrm)) - 0.5 * (band[0] + band[1])) / (band[1] - band[0])
    return int(np.sign(m)) if HAND_SIDE_BANDS[0] <= abs(m) <= HAND_SIDE_BANDS[1] else 0


def register_lines(image, neck: NeckGeometry, *, refine: bool = True, hand_px=None,
                   memo: dict | None = None) -> Registration:
    """Register a photo from the fret wires and strings it shows (module doc).

    Parameters
    ----------
    image : ndarray (H, W, 3) uint8 BGR (or (H, W) gray: the bass side then needs ``hand_px``)
    neck : NeckGeometry
    hand_px : array_like, shape (21, 2), optional
        The fretting hand's landmarks (OpenCV px of ``image``, MediaPipe order, NaN where
        missing): its knuckles tell the treble side where they lie beside the neck.
    memo : dict, optional
        Kept between calls on the same ``image``: what does not depend on the hand (the
        working image, the segments, the strings' direction and band, each band's wires and
        their numbering, the board's edges) is found once and kept here, so that a call
        again with ``hand_px`` (after a :data:`HAND_SIDE` refusal) redoes only the treble
        side and the fits after it. The same registration as without it.

    Returns
    -------
    Registration
        ``extra``: ``model`` ("lines" or "lines+strings"), ``wires`` (the numbered
        wires: fret numbers), ``refuse_px``, ``skin`` (treble/bass side fractions),
        ``side_from`` (``"hand"`` or ``"skin"``), ``turn_deg`` (the quarter turns,
        counter-clockwise, of the copy it registered on: :data:`TURNS`), ``points`` (the
        coarse fit's wire ends at the band's edges, before the refit to the strings: for
        the points the registration stands for, :func:`pose_points`).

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
        memo = {} if memo is None else memo
        if "small" not in memo:
            s = min(1.0, WORK_SIDE_PX / max(image.shape[:2]))
            memo["small"] = (s, cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else image)
        s, small = memo["small"]
        hand = None if hand_px is None else np.asarray(hand_px, float) * s
        return _to_full_px(_register_turned(small, neck, refine, hand, memo), s)
    except cv2.error as e:
        raise InputError(f"OpenCV failed on the photo: {str(e).strip().splitlines()[-1][:100]}") from None


def register_lines_or_with_hand(image, neck: NeckGeometry, hand_px, *, refine: bool = True,
                                memo: dict | None = None) -> Registration:
    """:func:`register_lines`, and where it is refused for the treble side alone
    (:data:`HAND_SIDE`), again with the fretting hand's landmarks (its findings kept), as
    ``vpcalib measure`` does with its detected hand.

    Parameters
    ----------
    hand_px : array_like (21, 2), callable or None
        The hand's landmarks (OpenCV px of ``image``), or a function of no arguments that
        returns them or None (called only after such a refusal: a hand detector), or None.
    """
    memo = {} if memo is None else memo
    try:
        return register_lines(image, neck, refine=refine, memo=memo)
    except InputError as ex:
        if ex.reason != HAND_SIDE or hand_px is None:
            raise
        hand = hand_px() if callable(hand_px) else hand_px
        if hand is None:
            raise
    return register_lines(image, neck, refine=refine, hand_px=hand, memo=memo)


def _turns(image, memo: dict) -> tuple:
    """The quarter turns (:func:`~vpcalib.photos.detector.quarter_turn_variant`) line detection
    tries, in order: (0, 2) where the strings run across the image, else (1, 3)."""
    if not TURNS:
        return (0,)
    e = _axes(image, memo)[2]
    return (0, 2) if abs(e[0]) >= abs(e[1]) else (1, 3)


def _register_turned(image, neck: NeckGeometry, refine: bool, hand_px, memo: dict) -> Registration:
    """:func:`_register_lines` on ``image`` turned by each of :func:`_turns` in turn: the first
    registration, mapped back to ``image``'s pixels (``extra["turn_deg"]``), else the first
    turn's refusal (a :data:`HAND_SIDE` one where a turn had it and no hand was given: the
    hand may lift it). Where every turn is refused, the turns again with three wires where the
    strings confirm them (:data:`~vpcalib.photos.neck_numbering.MIN_WIRES_CONFIRMED`; the
    refusal reported is still the first one). Each turn keeps its findings in a memo of its
    own inside ``memo``."""
    refused = []
    # fewer wires (where the strings confirm them) only where no turn registers with MIN_WIRES
    for min_wires in sorted({MIN_WIRES, MIN_WIRES_CONFIRMED}, reverse=True):
        stage = []
        for k in _turns(image, memo):
            if k == 0:
                v, img, sub, hand = None, image, memo, hand_px
            else:
                v = quarter_turn_variant(image.shape[1::-1], k)
                sub = memo.setdefault(("turn", k), {})
                # np.rot90 turns counter-clockwise on screen, as the variant's map does
                img = sub.setdefault("image", np.ascontiguousarray(np.rot90(image, k)))
                hand = None if hand_px is None else v.forward(hand_px)
            try:
                reg = _register_lines(img, neck, refine, hand, sub, min_wires)
            except InputError as ex:
                stage.append(ex)
                continue
            reg = reg if v is None else _mapped_back(reg, np.vstack([v.matrix, [0.0, 0.0, 1.0]]))
            reg.extra["turn_deg"] = 90 * k
            return reg
        side = [ex for ex in stage if ex.reason == HAND_SIDE]
        if side and hand_px is None:
            raise side[0]         # the hand may lift it (register_lines_or_with_hand)
        refused += stage
    raise refused[0]


def _to_full_px(reg: Registration, s: float) -> Registration:
    """``reg`` found on the photo scaled by ``s``, in the full photo's pixels."""
    return reg if s == 1 else _mapped_back(reg, np.diag([s, s, 1.0]))


def _mapped_back(reg: Registration, A: np.ndarray) -> Registration:
    """``reg`` found on a copy of an image made by the affine map ``A`` (3, 3: image px -> copy
    px; a scale or a quarter turn), in the image's pixels: the homography, the wire points, and
    the RMS and its refusal level (px) by the map's scale."""
    H = reg.H_img_to_neck @ A
    Ainv = np.linalg.inv(A)
    P = np.array([p["xy_px"] for p in reg.extra["points"]], float).reshape(-1, 2) @ Ainv[:2, :2].T + Ainv[:2, 2]
    scale = float(np.sqrt(abs(np.linalg.det(A[:2, :2]))))
    extra = dict(reg.extra, refuse_px=float(reg.extra["refuse_px"]) / scale,
                 points=[dict(p, xy_px=[float(x), float(y)]) for p, (x, y) in zip(reg.extra["points"], P)])
    return Registration(H / H[2, 2], None, None, reg.rms_px / scale, reg.n_points, extra)


def _number(gray, u, sup, lines, bw, neck: NeckGeometry, e, nrm=None, band=None, tilt=0.0, widths=None,
            min_wires: int = MIN_WIRES) -> tuple:
    """:func:`number_wires` at both ends of the pattern: the one that passes, else raise
    (both pass: ambiguous). Where neither passes, the inlay dots (:func:`_number_by_dots`,
    given ``nrm``, ``band``, ``tilt``) may number the wires without the nut."""
    if len(u) < min_wires:
        raise InputError(f"{len(u)} fret wires found across the strings; need {min_wires}")

    def strength(lines_, sp_px):
        return wire_strength(gray, lines_, e, sp_px)

    done, why = [], []
    for flip in (False, True):
        try:
            done.append(number_wires(u, sup, lines, bw, neck, flip, e, gray.shape, strength, widths=widths,
                                     min_wires=min_wires))
        except InputError as ex:
            why.append(ex.message)
    if len(done) == 2:
        raise InputError("a nut-like line at both ends of the fret pattern: fret numbering ambiguous")
    if not done:
        # the reason of the reading whose nut end has the wider spacing (the likelier one: on
        # the real photos with 4+ wires and a marked nut, the right end on 39 of 48)
        gaps = np.diff(np.sort(u))
        k = max(1, len(gaps) // 2)
        nut_high = float(np.median(gaps[-k:])) > float(np.median(gaps[:k]))
        if DOTS and band is not None:
            by_dots = _number_by_dots(gray, u, sup, lines, bw, neck, e, nrm, band, tilt)
            if by_dots is not None:
                return by_dots
        raise InputError(why[int(nut_high)])
    return done[0]


def _number_by_dots(gray, u, sup, lines, bw, neck: NeckGeometry, e, nrm, band, tilt):
    """The wires numbered by the inlay dots (:mod:`vpcalib.photos.neck_inlays`) where the nut
    cannot: at each end of the pattern, the fret spaces from two before the first wire on
    the map to one past the last measured (:func:`space_dots`), the shifts the dots
    allow (:func:`dot_shifts`, the first wire at fret 0..12), each checked by
    :func:`number_wires` from that wire; the numbering when exactly one (end, shift) passes,
    else None."""
    passed = {}
    for flip in (False, True):
        num = relative_numbers(u, neck, flip)
        if num is None or int((num[0] > -99).sum()) < MIN_WIRES:
            continue
        rel = num[0]
        on = rel > -99
        r0 = int(rel[on].min())
        R = rel[on] - r0
        sgn = -1.0 if flip else 1.0
        # the map is the same for every shift (the pattern is self-similar): fit it with the
        # first wire at fret 12, so that the spaces before it stay on the neck
        sol = fit_1d(neck.fret_x(R + 12.0), sgn * u[on])
        m = np.arange(-2, int(R.max()) + 2)
        edges = sgn * pred_1d(sol, neck.fret_x(m + 12.0))
        c, seen = space_dots(gray, e, nrm, band, tilt, edges)
        for sh in sorted({d[0] for d in dot_shifts(c, seen, -1, range(0, 13))}):
            try:
                res = number_wires(u, sup, lines, bw, neck, flip, e, gray.shape, first=sh)
            except InputError:
                continue
            passed[flip, sh] = res
    if len(passed) != 1:
        return None
    (flip, sh), (wires, U, checks) = next(iter(passed.items()))
    return wires, U, dict(checks, inlay_dots=True)


def _axes(image, memo: dict) -> tuple:
    """``(gray, segments, e, nrm, band, skin)`` of the working image (kept in ``memo``), or raise
    where it shows no neck."""
    import cv2

    if "axes" not in memo:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        seg, _ = find_segments(gray)
        if len(seg) < 10:
            raise InputError(f"only {len(seg)} line segments in the photo")
        memo["axes"] = (gray, seg, *neck_axes(seg, gray.shape), skin_mask(image))
    return memo["axes"]


def _register_lines(image, neck: NeckGeometry, refine: bool, hand_px=None, memo: dict | None = None,
                    min_wires: int = MIN_WIRES) -> Registration:
    """:func:`register_lines` on the working image; ``memo`` as there (a dict); ``min_wires`` as
    :func:`~vpcalib.photos.neck_numbering.number_wires`'s."""

    memo = {} if memo is None else memo
    gray, seg, e, nrm, band, skin = _axes(image, memo)
    found = {}              # the first pass's wires and tilt, for the board's edges
    try:
        return _register_band(image, gray, seg, e, nrm, band, skin, neck, refine, hand_px, found, memo, min_wires)
    except InputError as first:
        if BOARD_MIN_WIRES <= 0:
            raise
        # where the band from the strings does not register: the band narrowed (or
        # widened) to the board's edges, where the wires end, and everything tried again
        # (the nut's full-width check, the board's aspect and the strings' offset all
        # measure against the band)
        if "u" not in found:
            raise
        if "board_band" not in memo:
            memo["board_band"] = board_band(gray, e, nrm, band, found["u"], found["tilt"])
        nb = memo["board_band"]
        if max(abs(nb[0] - band[0]), abs(nb[1] - band[1])) < BOARD_MIN_MOVE * (band[1] - band[0]):
            raise
        try:
            reg = _register_band(image, gray, seg, e, nrm, nb, skin, neck, refine, hand_px, None, memo, min_wires)
        except InputError:
            raise first from None
        if reg.extra.get("string_shift_mm", 0.0) != 0.0:
            # the board's edges are where the wires end: strings a string over them
            # contradict the band (on the even photos: image30, a string off)
            raise first from None
        reg.extra["checks"]["board_band"] = True
        return reg


def _register_band(image, gray, seg, e, nrm, band, skin, neck: NeckGeometry, refine: bool,
                   hand_px=None, found: dict | None = None, memo: dict | None = None,
                   min_wires: int = MIN_WIRES) -> Registration:
    """:func:`_register_lines` with the fretboard band given; ``found`` (a dict) gets the
    wires found (``u``) and their tilt (``tilt``) before the numbering. The wires (per band)
    and their numbering (per band and ``min_wires``; :func:`_band_wires`, not the hand's
    business) are kept in ``memo``."""
    import cv2

    memo = {} if memo is None else memo
    key = ("wires", float(band[0]), float(band[1]))
    if key not in memo:
        memo[key] = _band_wires(gray, seg, e, nrm, band, skin)
    u, sup, lines, tilt, widths = memo[key]
    if (key, min_wires) not in memo:
        try:
            memo[key, min_wires] = _number_or_profile(gray, u, sup, lines, band[1] - band[0], neck, e, nrm, band,
                                                      tilt, widths, min_wires)
        except InputError as refused:
            memo[key, min_wires] = refused
    numbered = memo[key, min_wires]
    if found is not None:
        found.update(u=u, tilt=tilt)
    if isinstance(numbered, InputError):
        raise numbered
    wires, U, checks = numbered
    if min_wires < MIN_WIRES and len(wires) >= MIN_WIRES:
        # the MIN_WIRES stage (the same hand) numbered this band the same and was refused after
        # the numbering: the fits below would refuse it again
        raise InputError(f"this band's {len(wires)}-wire numbering was refused before")
    # the bass side: away from the hand (its knuckles where given, else its skin)
    umin, umax = float(min(U)), float(max(U))
    side = _hand_side(hand_px, nrm, band)
    if image.ndim != 3 and not side:
        raise InputError("a gray photo: the fretting hand's skin colour is needed to tell the 6th string "
                         "from the 1st", reason=HAND_SIDE)
    s_hi, s_lo = ((_skin_fraction(image, e, nrm, band, +1, umin, umax),
                   _skin_fraction(image, e, nrm, band, -1, umin, umax)) if image.ndim == 3 else (0.0, 0.0))
    if not side and not (max(s_hi, s_lo) >= SKIN_RATIO * min(s_hi, s_lo) and max(s_hi, s_lo) > 0.05):
        raise InputError(f"the fretting hand's side is unclear (skin {s_lo:.2f} / {s_hi:.2f} beside the "
                         "neck): cannot tell the 6th string from the 1st", reason=HAND_SIDE)
    treble_is_w1 = side > 0 if side else s_hi > s_lo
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
        raise InputError(f"the wires found fit a fretboard's wires only to {rms:.1f} px RMS (refused above "
                         f"{refuse_px:.1f} px)")
    H = np.linalg.inv(Hn)
    extra = {"plane_z_mm": 0.0, "model": "lines", "refuse_px": refuse_px, "wires": sorted(wires),
             "skin": [round(min(s_hi, s_lo), 3), round(max(s_hi, s_lo), 3)], "points": points,
             "side_from": "hand" if side else "skin",
             "checks": dict(checks)}          # its own: the numbering's is kept in the memo
    reg = Registration(H / H[2, 2], None, None, rms, len(points), extra)
    if refine:
        reg = _refine_strings(image, reg, neck, points, max(wires))
    return reg


def _band_wires(gray, seg, e, nrm, band, skin) -> tuple:
    """``(u, sup, lines, tilt, widths)`` of a band: the wires found across it (LSD, the ridge
    profile), their tilt, and the strings' convergence
    (:func:`~vpcalib.photos.neck_wires.string_convergence`), for :func:`_number_or_profile`.
    Nothing here depends on the hand."""
    bw = band[1] - band[0]
    u, sup, lines, tilt = lsd_wires(seg, e, nrm, band, skin)
    if RIDGE_SHARE < 1:
        rw = ridge_wires(gray, e, nrm, band, tilt)
        u, sup, lines = merge_wires((u, sup, lines), rw, bw)
        if len(rw[0]):          # the ridge wires' tilt (the one showing the most) for the profile
            d = rw[2][0, 1] - rw[2][0, 0]
            tilt = float(np.arctan2(d @ e, d @ nrm))
    return u, sup, lines, tilt, string_convergence(seg, e, nrm, band, gray.shape)


def _number_or_profile(gray, u, sup, lines, bw, neck: NeckGeometry, e, nrm, band, tilt, widths=None,
                       min_wires: int = MIN_WIRES) -> tuple:
    """:func:`_number` on the wires found, else with the profile's wires added between them."""
    try:
        return _number(gray, u, sup, lines, bw, neck, e, nrm, band, tilt, widths, min_wires)
    except InputError as first:
        # where the wires found do not register: the profile along the strings summed
        # across them (fingers break wires into pieces too short for LSD and the ridge share)
        if PROFILE_Z <= 0:
            raise
        pu, ps, pl = profile_wires(gray, e, nrm, band, tilt)
        # only between the wires already found: the gaps filled, the pattern's ends (the
        # nut's evidence among them) left to the first pass
        inner = (len(u) >= 2) & (pu > (u.min() if len(u) else 0.0)) & (pu < (u.max() if len(u) else 0.0))
        more = merge_wires((u, sup, lines), (pu[inner], ps[inner], pl[inner]), bw)
        if len(more[0]) == len(u):
            raise
        try:
            wires, U, checks = _number(gray, *more, bw, neck, e, nrm, band, tilt, widths, min_wires)
        except InputError:
            raise first from None
        return wires, U, dict(checks, profile_wires=True)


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
    :data:`STRING_MARGIN` of it (a string-shifted fit puts every finger on the wrong string),
    or when a string one spacing beyond the six is seen (:data:`SEVENTH_STRING`: the outer
    string the fit left out), or when the strings lie closer than
    :data:`MIN_STRING_SPACING_PX` in the photo."""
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
            best = (score, r, shift, sup)
    if best is None:
        raise InputError("the strings in the photo do not confirm the wires' registration")
    score, r, shift, sup = best
    sp_px = nut_spacing_px(r, neck)
    if not sp_px >= MIN_STRING_SPACING_PX:
        raise InputError(f"the strings are {sp_px:.1f} px apart at the nut (at least {MIN_STRING_SPACING_PX:.0f} "
                         "px to tell them apart): string numbering ambiguous")
    if score < MIN_STRING_SHARE:
        raise InputError(f"not all six strings found along the registration (weakest {score:.2f} of the mean): "
                         "string numbering ambiguous")
    second = sorted(scores)[-2] if len(scores) > 1 else 0.0
    if score - second < STRING_MARGIN:
        raise InputError(f"the strings fit about as well one string over (weakest string {score:.2f} against "
                         f"{second:.2f} of the mean): string numbering ambiguous")
    # a seventh string: where the board has none, one spacing beyond either outer string
    # (looked for within 0.2 spacings: a fit one string over puts the real string there, and the
    # board's edge, 0.5 spacings beyond the outer string, stays out of reach)
    src, _, _ = string_points(image, r, neck, n_frets, strings=(-1, N_STRINGS), reach=SEVENTH_REACH)
    seventh = max(int((src[:, 1] < 0).sum()), int((src[:, 1] > 0).sum())) / max(float(sup.mean()), 1.0)
    if seventh >= SEVENTH_STRING:
        raise InputError(f"a seventh string is seen beside the six fitted ({seventh:.2f} of their mean support): "
                         "the strings may be one over, string numbering ambiguous")
    r.extra.update(string_shift_mm=round(shift, 2), string_share=round(score, 3))
    return r


def pose_points(reg: Registration, neck: NeckGeometry) -> list:
    """The points a line registration stands for, in the neck_points schema: each numbered wire's
    crossing with each of the six strings (``string_fret``; the nut's ``nut_string``), placed in
    the photo by the registration's homography.

    The pose is fitted to these, not to ``extra["points"]``: those are the coarse fit's wire ends
    at the band's edges, which the refit to the strings corrects (by up to the coarse fit's
    3 % of the image diagonal, and by a string spacing where the band sat a string off), so a
    pose fitted to them is refused far above the marks' noise where the registration is right.
    The homography is fitted mostly to the strings, so the points lie at the strings' height.
    """
    # (not neck_mm_to_image_px: its cv2.perspectiveTransform rounds differently, and one
    # fingertip of the real photos without marks, image120's, then reads another string)
    Hinv = np.linalg.inv(reg.H_img_to_neck)
    out = []
    for n in reg.extra["wires"]:
        x = float(neck.fret_x(int(n)))
        for num in range(1, N_STRINGS + 1):
            q = Hinv @ np.array([x, float(neck.string_y(N_STRINGS - num, x)), 1.0])
            p = {"kind": "nut_string" if n == 0 else "string_fret", "string": num,
                 "xy_px": [float(q[0] / q[2]), float(q[1] / q[2])]}
            if n:
                p["fret"] = int(n)
            out.append(p)
    return out


def neck_pose_from_lines(image, neck: NeckGeometry, camera, *, where: str = "", hand_px=None,
                         memo: dict | None = None) -> NeckPoseResult:
    """The neck pose (known ``camera``) from the photo's lines: :func:`register_lines`'s
    numbered wire points registered with the camera
    (:func:`vpcalib.photos.neck_pose.register_points`); ``ok`` False with the reason
    when the photo is refused (and its ``reason`` code: :data:`HAND_SIDE`,
    :data:`vpcalib.photos.neck_pose.MISFIT`). ``hand_px``: the fretting hand's landmarks, as for
    :func:`register_lines`. ``memo``: a dict kept between calls on the same image (and the
    same hand, where one is given) in other candidate cameras; the line registration does
    not depend on the camera, so it is made once (~0.1 s) and only the pose is fitted again;
    and what it found before the treble side (:func:`register_lines`'s ``memo``) is kept for
    a call again with the hand after a :data:`HAND_SIDE` refusal."""
    key = "lines" if hand_px is None else "lines+hand"
    try:
        if memo is not None and key in memo:
            reg = memo[key]
        else:
            reg = register_lines(image, neck, hand_px=hand_px, memo=memo)
            if memo is not None:
                memo[key] = reg
        reg = register_points(pose_points(reg, neck), neck, camera, renumber=False,
                              where=f"{where}: line detection", what="the wires and strings found")
    except InputError as e:
        return NeckPoseResult(False, None, None, (), "lines", f"line detection refused: {e.message}",
                              reason=e.reason)
    return NeckPoseResult(True, reg.pose, reg.rms_px, (), "lines", "", where)
