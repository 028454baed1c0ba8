"""Whether a per-photo fit is plausible: a fit the data cannot support is ``failed``, never ``ok``.

The fit always returns a minimum; on a photo the hand model cannot explain
(landmarks of another hand, a mirrored hand, points in the wrong order,
wrong coordinates) that minimum is a hand pose the photo does not show. Four
checks, each with the reason it gives:

* a hand too small in the image for its landmarks to pin the angles (a few px
  a finger segment: the detector's noise is a segment's length);
* reprojection RMS far above both the photo's robust scale (the landmark
  noise, :func:`vpcalib.measure.photo_fit.robust_scale_px_of`) and the hand
  model's own misfit to a real hand (a few % of the hand's size in the image:
  real proportions differ from the model's);
* many joint angles pinned to their limits (the fit pushing against the
  anatomy to reach points it cannot reach);
* an absurd hand distance from the camera (a 185 mm hand seen as a few px,
  or filling a metre-wide image from a few cm: wrong intrinsics or coordinates).
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.hand import N_LANDMARKS
from vpcalib.measure.inputs import PhotoInput, box_diagonal_px, points_box_diagonal_px
from vpcalib.measure.options import FitOptions
from vpcalib.measure.photo_fit import PhotoFit, robust_scale_px_of

#: Reprojection RMS over the landmarks seen above this many robust scales ...
MAX_RMS_ROBUST = 3.0
#: ... and above this fraction of the landmarks' box diagonal: failed (the 8 real
#: hands of ../shared/data/real/hand-photos fit at 1.4-6.4 %, synthetic ones at ~0.3 %).
MAX_RMS_FRAC = 0.10
#: A fit kept (under MAX_RMS_FRAC) but above this fraction warns: beyond the worst of the 8
#: annotated real hands (6.4 %). Of the 59 fitted real guitar photos 6 are above it; their
#: fitted fingertips lie a median 16.7 % of the hand's size from the annotated ones, against
#: 4.9 % on the others (tests/test_fit_real.py, docs/measure.md).
POOR_RMS_FRAC = 0.065
#: Normalised angles within this of 0 or 1 count as pinned to a limit ...
PIN_TOL = 0.005
#: ... and more than this many pinned DOFs (of 20) fail the photo. An open hand
#: legitimately has its PIP flexions at 0 (4 DOFs) and its abductions anywhere.
MAX_PINNED = 10
#: A hand whose landmarks' box diagonal (px, in its smallest view) is under this:
#: failed. Its finger segments are ~4 px, the size of the detector's error there.
#: (The smallest of the 60 real guitar photos' fretting hands spans 82 px.)
MIN_HAND_DIAG_PX = 40.0
#: Median landmark depth (mm) outside this range: absurd hand distance.
DEPTH_RANGE_MM = (50.0, 5000.0)


def poor_fit(rms_px: float, diag_px: float | None) -> str:
    """A warning for a fit kept but poor (RMS above :data:`POOR_RMS_FRAC` of the hand's box
    diagonal ``diag_px``), or ''."""
    if not diag_px or not rms_px > POOR_RMS_FRAC * diag_px:
        return ""
    return (f"poor fit: reprojection RMS {rms_px:.1f} px is {100 * rms_px / diag_px:.1f} % of the hand's size in "
            f"the image (real hands fit within {100 * POOR_RMS_FRAC:g} %): its angles and fingertips are "
            f"uncertain; look at its overlay in the report")


#: A detector hand re-found by fewer than this many of its test-time-augmented passes is uncertain.
MIN_TTA_CONFIRM = 2
#: The first words of :func:`uncertain_hand`'s warning.
UNCERTAIN_HAND = "uncertain hand:"


def uncertain_hand(tta_found: int, tta_run: int, neck_search: bool, *, tta_asked: bool,
                   right_on_neck: bool = False) -> str:
    """A warning for a fit kept from detector landmarks the detector itself does not confirm, or ''.

    The fit cannot tell a plausible hand pose from the right one: a detector hand placed wrong
    (another part of the photo, the hand seen mirrored) often fits as well as a right one. Three
    signs of the detector's own doubt, each of them enough (the arguments are the
    :class:`~vpcalib.photos.detector.Detection`'s fields of those names):

    * fewer than :data:`MIN_TTA_CONFIRM` of the ``tta_run`` test-time-augmented passes re-found
      the hand on crops around its own points (where ``tta_asked``; ``tta_found`` 0: none did, or
      the fit refused the fused points and the first pass alone was fitted);
    * ``neck_search``: the hand came from the search along the neck (the landmark model alone: the
      palm detector saw no hand in any copy of the photo);
    * ``right_on_neck``: the detector saw a right hand where the neck implies the left
      (MediaPipe's handedness comes from the same model as its points: a hand read mirrored).

    Chosen on the even-numbered real guitar photos under the transforms of
    ``scripts/measure_transforms.py`` (identity, upscaled, downscaled, turned, darkened, JPEG,
    padded; 236 fitted photos): the photos flagged had 72 of 167 tips within half a fret against
    529 of 563 on the others, and 3 of the 22 fits whose tips are far off (with no poor-fit
    warning) were left unflagged. Held out, the odd photos: 51 of 154 against 549 of 587; 9 of 31
    left. (Three or more passes asked: flags most photos, the third pass runs only on doubt.)
    """
    why = []
    if tta_asked and tta_found < MIN_TTA_CONFIRM:
        why.append(f"only {tta_found} of its {tta_run} test-time-augmented detector passes found the hand again"
                   if tta_found else "no test-time-augmented detector pass confirmed the hand's points")
    if neck_search:
        why.append("the palm detector saw no hand: found by the landmark model alone along the neck")
    if right_on_neck:
        why.append("the detector saw a right hand where the neck implies the left (points read mirrored?)")
    if not why:
        return ""
    return (f"{UNCERTAIN_HAND} {'; '.join(why)}: such hands' fitted fingertips are often far from the photo's "
            f"(on real guitar photos under half of them within half a fret, against 94 % otherwise); look at "
            f"its overlay in the report")


def implausible(f: PhotoFit, p: PhotoInput, opts: FitOptions = FitOptions()) -> str:
    """Why the fit ``f`` of photo ``p`` cannot be trusted ('' when it can).

    Parameters
    ----------
    f : PhotoFit
        Numpy arrays, single- or multi-view (as :func:`fit_many` returns it).
    p : PhotoInput
    opts : FitOptions
        The options the photo was fitted with.

    Returns
    -------
    str
        One sentence naming the check that failed and its numbers.
    """
    w = np.reshape(np.asarray(p.weight, float), (-1, N_LANDMARKS))
    xy = np.reshape(np.asarray(p.observed_px, float), (-1, N_LANDMARKS, 2))
    # the views that show the hand at all (a view with under 2 landmarks has no size)
    sizes = [d for v, wv in zip(xy, w) if (d := points_box_diagonal_px(v, wv)) is not None]
    if sizes and min(sizes) < MIN_HAND_DIAG_PX:
        return (f"the hand spans only {min(sizes):.0f} px in the image (under {MIN_HAND_DIAG_PX:.0f} px its "
                f"landmarks cannot pin the joint angles): photograph the hand larger, or at a higher resolution")
    res = np.reshape(np.asarray(f.residuals_px, float), (-1, N_LANDMARKS))[w > 0]
    rms = float(np.sqrt(np.mean(res ** 2))) if res.size else 0.0
    scale = robust_scale_px_of(p, opts)
    diag = box_diagonal_px(p)
    if rms > max(MAX_RMS_ROBUST * scale, MAX_RMS_FRAC * diag):
        return (f"implausible fit: reprojection RMS {rms:.1f} px is {100 * rms / max(diag, 1e-9):.0f} % of the "
                f"hand's size in the image ({diag:.0f} px) and {rms / scale:.1f} times the landmark noise "
                f"scale {scale:.1f} px (landmarks of another hand, or points in the wrong order?)")
    a = np.asarray(f.a, float)
    pinned = int(np.sum((a < PIN_TOL) | (a > 1 - PIN_TOL)))
    if pinned > MAX_PINNED:
        return (f"implausible fit: {pinned} of 20 joint angles pinned to their range-of-motion limits "
                f"(the hand model cannot reach the landmarks)")
    z = np.reshape(np.asarray(f.landmarks_cam_mm, float), (-1, N_LANDMARKS, 3))[..., 2][w > 0]
    depth = float(np.median(z)) if z.size else 0.0
    if not DEPTH_RANGE_MM[0] <= depth <= DEPTH_RANGE_MM[1]:
        return (f"implausible fit: the hand is {depth / 1000:.2f} m from the camera (outside "
                f"{DEPTH_RANGE_MM[0] / 1000:g}-{DEPTH_RANGE_MM[1] / 1000:g} m): wrong camera intrinsics, "
                f"or landmarks not in pixels?")
    return ""
