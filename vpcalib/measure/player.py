"""All photos of one player (:func:`fit_player`): multi-start, borrowed starts,
alternative landmark sets, the joint segment-length fit and the final refit."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import bucket_size, pad_rows
from vpcalib.core.hand import N_LANDMARKS, HandGeometry
from vpcalib.measure.hand_fit import PIN_SCALE, HandFit, fit_hand
from vpcalib.measure.inputs import PhotoInput, check_input, stack_obs
from vpcalib.measure.options import FitOptions
from vpcalib.measure.photo_fit import PhotoFit, camera_of, fit_many, inlier_rms_px
from vpcalib.measure.starts import PALM_PLANE_LANDMARKS, multiview_guesses
from vpcalib.photos.camera_model import CameraModel

#: A photo whose fit is worse than this many robust scales (inlier RMS) tries
#: the other photos' poses as starts.
POOR_FIT = 3.0
#: How many of the other photos' poses such a photo tries.
N_BORROWED = 4


def _borrow_starts(inputs, fits, hand, camera, opts: FitOptions) -> None:
    """Refit failed or poor photos from the poses of the well-fitted ones (in place).

    Neck-frame palm poses of one player's photos are alike (the hand sits on
    the same neck), so where PnP had too little to go on (palm hidden) the
    others' fits are good starts. Only photos with a known neck take part.
    """
    good = [k for k, f in enumerate(fits) if isinstance(f, PhotoFit) and inputs[k].neck_known
            and inlier_rms_px(f) < POOR_FIT * opts.robust_scale_px]
    if not good:
        return
    good.sort(key=lambda k: inlier_rms_px(fits[k]))
    redo = [k for k, (p, f) in enumerate(zip(inputs, fits)) if p.neck_known and not check_input(p)
            and (not isinstance(f, PhotoFit) or inlier_rms_px(f) >= POOR_FIT * opts.robust_scale_px)]
    if not redo:
        return
    starts = [None] * len(inputs)
    for k in redo:
        starts[k] = np.stack([fits[j].y for j in good if j != k][:N_BORROWED])
    sub = [inputs[k] for k in redo]
    again = fit_many(sub, hand, camera, opts, y_start=[starts[k] for k in redo])
    for k, f in zip(redo, again):
        if isinstance(f, PhotoFit) and (not isinstance(fits[k], PhotoFit) or f.cost < fits[k].cost):
            fits[k] = f


@dataclass(frozen=True)
class PlayerFit:
    """Result of :func:`fit_player`.

    Attributes
    ----------
    hand : HandGeometry
        The hand used for the final fits (fitted, or the given one).
    fits : list
        Per photo, a PhotoFit (numpy) or a str (why it failed).
    hand_fit : HandFit or None
        The joint segment-length fit, when one was made.
    message : str
        Why the segment lengths were not fitted, if they were not.
    chosen : list
        Per photo, the index of the alternative input used (-1: the input itself).
    scale_source : str
        Where the hand's absolute size comes from: ``"neck"`` (pressed fingertips on a
        known neck), ``"assumed"`` (the starting hand's length, kept: 2D landmarks alone
        cannot tell a big hand far away from a small one near; only the proportions
        were fitted) or ``"given"`` (nothing fitted).
    n_hand_photos : int
        Photos the segment-length fit used.
    reason : str
        Why the size is not the one the neck gave, as a code ("" for none):
        :data:`SCALE_NOT_PINNED` where the contacts on the neck gave a size no human hand has
        (the hand's depth against the neck not pinned; ``message`` starts with why).
    """

    hand: HandGeometry
    fits: list
    hand_fit: HandFit | None
    message: str = ""
    chosen: list = None
    scale_source: str = "given"
    n_hand_photos: int = 0
    reason: str = ""


#: :attr:`PlayerFit.reason` where the size from the contacts on the neck was refused (outside
#: :data:`HAND_SCALE_RANGE`: the hand's depth against the neck is not pinned by the photos).
SCALE_NOT_PINNED = "scale_not_pinned"
#: Without a neck, the finger proportions are fitted only from this many photos in one
#: camera at least: one view confounds a finger's length with its pose (and, on a real
#: hand, with the model's own misfit: one real hand photo fitted alone came back with 8 of
#: 21 landmarks dropped against 1 with the starting hand).
MIN_PROPORTION_PHOTOS = 3
#: A hand scale (against the starting 185 mm hand) the contacts on a neck may give: adult
#: hands run about 160-215 mm wrist crease to middle tip, children's from about 130. A size
#: outside this is not measured but a fit that did not pin the hand's depth (one real
#: folder gave 0.27: a 49 mm hand, from one photo); the size is then assumed.
HAND_SCALE_RANGE = (0.65, 1.35)
#: An alternative landmark set must lower the cost by this many c^2 (c the
#: robust scale in sigma units: the cost of one dropped landmark).
ALT_MARGIN = 0.5
#: ... and is tried only where a point it moves is this many robust scales off.
ALT_MIN_RESIDUAL = 4.0


def _alt_may_help(p: PhotoInput, alt: PhotoInput, f: PhotoFit, opts: FitOptions) -> bool:
    """Whether a re-labelled landmark set can beat the fit: only if a point it moves
    off a landmark disagrees with the fit there by :data:`ALT_MIN_RESIDUAL` robust
    scales at least (a well-fitted point moved away would only add an outlier; a
    wrong joint level is a segment off, tens of px, while a partly hidden
    marker's off-centre blob is a few px off)."""
    w0 = np.reshape(np.asarray(p.weight, float), (-1, N_LANDMARKS))
    xy0 = np.reshape(np.asarray(p.observed_px, float), (-1, N_LANDMARKS, 2))
    xy1 = np.reshape(np.asarray(alt.observed_px, float), (-1, N_LANDMARKS, 2))
    res = np.reshape(np.asarray(f.residuals_px), (-1, N_LANDMARKS))
    moved = (w0 > 0) & ~np.all(np.isclose(xy0, xy1, equal_nan=True), axis=-1)
    return bool(np.any(res[moved] > ALT_MIN_RESIDUAL * opts.robust_scale_px))


def _moves_palm(p: PhotoInput, alt: PhotoInput) -> bool:
    xy0 = np.reshape(np.asarray(p.observed_px, float), (-1, N_LANDMARKS, 2))[:, list(PALM_PLANE_LANDMARKS)]
    xy1 = np.reshape(np.asarray(alt.observed_px, float), (-1, N_LANDMARKS, 2))[:, list(PALM_PLANE_LANDMARKS)]
    return not np.allclose(xy0, xy1, equal_nan=True)


def _choose_alternatives(inputs, fits, alternatives, hand, camera, opts) -> list:
    """Per photo, which alternative landmark set (or -1 for none) fits with the lowest cost.

    Tried only where a landmark it moves has a residual above
    ``opts.robust_scale_px`` (:func:`_alt_may_help`); taken only when it lowers
    the cost by :data:`ALT_MARGIN` c^2 at least.
    """
    chosen = [-1] * len(inputs)
    if not alternatives:
        return chosen
    rows, starts, owner = [], [], []
    for k, alts in enumerate(alternatives):
        # only where some landmark disagrees with the fit: a clean photo keeps its labels
        if alts and isinstance(fits[k], PhotoFit) and np.max(fits[k].residuals_px) > opts.robust_scale_px:
            for j, alt in enumerate(alts):
                if not _alt_may_help(inputs[k], alt, fits[k], opts):
                    continue
                rows.append(alt)
                # the current fit (same pose, only a finger's labels differ), and a fresh
                # PnP start where the swap moves a palm landmark (an MCP)
                pnp = multiview_guesses(alt, hand, camera_of(alt, camera))[:1] if _moves_palm(inputs[k], alt) else []
                starts.append(np.stack([fits[k].y] + pnp))
                owner.append((k, j))
    if not rows:
        return chosen
    # (no re-check: the current fit, their start, had its own)
    res = fit_many(rows, hand, camera, opts, y_start=starts, recheck=False)
    # A right swap turns a dropped landmark (cost ~c^2) into a fitted one; a
    # smaller gain is the refit finding a slightly better optimum, not a reason
    # to re-label.
    margin = ALT_MARGIN * (opts.robust_scale_px / opts.sigma_px) ** 2
    for (k, j), f in zip(owner, res):
        if isinstance(f, PhotoFit) and f.cost < fits[k].cost - margin:
            fits[k], chosen[k] = f, j
    return chosen


def _same_camera(a: CameraModel, b: CameraModel) -> bool:
    return bool(np.array_equal(np.asarray(a.k_matrix), np.asarray(b.k_matrix))
                and np.array_equal(np.asarray(a.dist), np.asarray(b.dist)))


def _joint_hand_fit(inputs: list, first: list, use: list, hand0: HandGeometry, camera, opts: FitOptions,
                    scale_weight: float) -> HandFit:
    """:func:`fit_hand` on the photos ``use`` (padded to a bucket; the copies weigh nothing), from
    their first-round optima; NumPy arrays."""
    n = len(use)
    pad = bucket_size(n) - n
    idx = pad_rows(use, n + pad)
    n_views = max(p.n_views for p in inputs)
    obs = stack_obs([inputs[k].obs(n_views, noise_px=inputs[k].noise_scale) for k in idx])
    y0 = jnp.asarray(np.stack([first[k].y for k in idx]))
    # Padding repeats a photo: that would count it twice; give copies zero weight.
    if pad:
        vis = np.asarray(obs.visible).copy()
        prs = np.asarray(obs.press).copy()
        vis[n:] = 0.0
        prs[n:] = 0.0
        obs = replace(obs, visible=jnp.asarray(vis), press=jnp.asarray(prs))
    hf = fit_hand(y0, obs, hand0, camera, opts, scale_weight=scale_weight)
    return jax.tree_util.tree_map(np.asarray, hf)


def fit_player(inputs: list, hand0: HandGeometry, camera: CameraModel, opts: FitOptions = FitOptions(),
               fit_segments: bool = True, alternatives: list | None = None) -> PlayerFit:
    """All photos of one player: segment lengths jointly, then each photo.

    1. every photo is fitted with ``hand0`` (multi-start); a photo that
       failed to start or fits poorly tries the good photos' poses; where
       ``alternatives[k]`` lists other landmark sets for photo k (e.g. a
       marker whose joint level is ambiguous), the one with the lowest cost
       replaces the input (``PlayerFit.chosen``);
    2. if ``fit_segments``, :func:`fit_hand` refines the hand on the photos
       whose neck is known and whose chord presses a string (their fingertips
       on the string plane give the scale), jointly with their poses; where
       there is none, on all fitted photos with the scale pinned to ``hand0``'s
       (``scale_source = "assumed"``: only the finger proportions are fitted);
    3. every photo is refitted with that hand (no contact term: fingertip
       positions, and so strings and frets, come from the image alone).
    """
    first = fit_many(inputs, hand0, camera, opts)
    _borrow_starts(inputs, first, hand0, camera, opts)
    chosen = _choose_alternatives(inputs, first, alternatives, hand0, camera, opts)
    inputs = [p if c < 0 else alternatives[k][c] for k, (p, c) in enumerate(zip(inputs, chosen))]
    use = [k for k, (p, f) in enumerate(zip(inputs, first))
           if not isinstance(f, str) and p.neck_known and p.press is not None and np.sum(p.press) > 0]
    if not fit_segments:
        return PlayerFit(hand0, first, None, "segment lengths not fitted (given hand used)", chosen)
    fitted = [k for k, f in enumerate(first) if not isinstance(f, str)]
    # the size from the contacts on a known neck, else (or where that size is no human
    # hand's) the proportions alone, the size pinned to the starting hand
    attempts = ([("neck", use, 0.0)] if use else []) + [("assumed", fitted, PIN_SCALE)]
    if not fitted:
        return PlayerFit(hand0, first, None, "segment lengths not fitted: no photo fitted", chosen)
    note, camera0 = "", camera
    for source, use, scale_weight in attempts:
        # the joint fit has one camera: the photos in the first such photo's camera
        camera = camera_of(inputs[use[0]], camera0)
        use = [k for k in use if _same_camera(camera_of(inputs[k], camera), camera)]
        n = len(use)
        if source == "assumed" and n < MIN_PROPORTION_PHOTOS:
            why = "" if note else "no photo with a known neck and a pressing finger gives the size, and "
            return PlayerFit(hand0, first, None,
                             f"{note}segment lengths not fitted: {why}the proportions need {MIN_PROPORTION_PHOTOS} "
                             f"photos in one camera (found {n}); the hand of --hand-length-mm is used (assumed)",
                             chosen, reason=SCALE_NOT_PINNED if note else "")
        hf = _joint_hand_fit(inputs, first, use, hand0, camera, opts, scale_weight)
        scale = float(np.exp(hf.log_scale))
        if source == "neck" and not HAND_SCALE_RANGE[0] <= scale <= HAND_SCALE_RANGE[1]:
            note = (f"the contacts on the neck gave a hand {scale:.2f} times the starting one from {n} photo(s), "
                    f"outside {HAND_SCALE_RANGE[0]:g}-{HAND_SCALE_RANGE[1]:g} (no human hand: the hand's depth "
                    "against the neck is not pinned by these photos), so not used; ")
            continue
        break
    hand = HandGeometry(segments_mm=jnp.asarray(hf.hand.segments_mm), bases_mm=jnp.asarray(hf.hand.bases_mm),
                        rom_rad=jnp.asarray(hf.hand.rom_rad))
    # warm starts: the joint optimum, or (photos not in the hand fit) round 1
    warm = [f.y if isinstance(f, PhotoFit) else None for f in first]
    for j, k in enumerate(use):
        warm[k] = hf.y[j]
    # No re-check (round 1 did it, and the warm start carries its outcome) and no
    # warm-up: every start is already an optimum for a hand within a few %.
    final = fit_many(inputs, hand, camera, opts, y_start=warm, recheck=False, warmup=False)
    if source == "neck":
        msg = f"hand size from the contacts of only {n} photo on the neck: weakly measured" if n == 1 else ""
    else:
        msg = (note or "hand size assumed, not measured: no photo with a known neck and a pressing finger (a "
               "single view cannot tell a big hand far away from a small one near); ") + (
            f"the finger proportions were fitted from {n} photo(s), the size is the starting hand length")
    return PlayerFit(hand, final, hf, msg, chosen, source, n, SCALE_NOT_PINNED if note else "")
