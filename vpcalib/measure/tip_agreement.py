"""Fingertips against annotated ones, in units of the local fret spacing (issue 17's goal).

The real guitar photos (``../shared/data/real/guitar-photos/``) mark, per
photo, the four fingertips (``imageN_fingers.csv``: index, middle, ring,
little; the *end* of each fingertip as seen) and the fret wires on the
6th-string edge (``imageN_frets.csv``). A fingertip counts as agreeing when
it lies within half the local fret spacing of the annotated one: the spacing
of the marked wire nearest the annotated tip to its nearer neighbour
(perspective shrinks the spacing along the neck, so it is taken where the tip
is). The distance is the plain image distance (px), across the neck
included: stricter than the distance along the neck alone.

Used by ``scripts/bench_real.py`` and the tests, for the detector's points and
for the fit's reprojected ones alike. Pixel coordinates are OpenCV (x, y).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Fret marks closer than this (px) to a neighbour are a repeated mark (annotation fault).
REPEAT_PX = 1.0


def half_fret_px(tip_px, frets_px) -> float:
    """Half the spacing (px) of the marked fret wire nearest ``tip_px`` to its nearer neighbour.

    Parameters
    ----------
    tip_px : array_like, shape (2,)
        An annotated fingertip, OpenCV (x, y) px.
    frets_px : array_like, shape (F, 2)
        Fret wires in order (NaN rows: not marked).

    Returns
    -------
    float
        px; NaN where fewer than two distinct wires are marked.
    """
    f = np.asarray(frets_px, float).reshape(-1, 2)
    f = f[np.all(np.isfinite(f), axis=1)]
    if len(f) < 2:
        return float("nan")
    k = int(np.argmin(np.linalg.norm(f - np.asarray(tip_px, float), axis=1)))
    gaps = [float(np.linalg.norm(f[j] - f[k])) for j in (k - 1, k + 1) if 0 <= j < len(f)]
    gaps = [g for g in gaps if g > REPEAT_PX]
    return 0.5 * min(gaps) if gaps else float("nan")


@dataclass(frozen=True)
class TipAgreement:
    """Per annotated fingertip of one photo.

    Attributes
    ----------
    finger : (T,) int
        0..3: index, middle, ring, little (the rows of ``imageN_fingers.csv``).
    error_px : (T,) float
        Distance of the given tip from the annotated one, px (NaN: no tip given).
    half_fret_px : (T,) float
        Half the local fret spacing, px (NaN where the frets cannot give one).
    """

    finger: np.ndarray
    error_px: np.ndarray
    half_fret_px: np.ndarray

    @property
    def within(self) -> np.ndarray:
        """(T,) bool: within half a fret spacing (False where either is unknown)."""
        with np.errstate(invalid="ignore"):
            return np.isfinite(self.error_px) & np.isfinite(self.half_fret_px) & (self.error_px <= self.half_fret_px)

    @property
    def error_frets(self) -> np.ndarray:
        """(T,) float: the error in fret spacings (0.5 = the goal's bound)."""
        return 0.5 * self.error_px / self.half_fret_px


def tip_agreement(tips_px, annotated_px, frets_px) -> TipAgreement:
    """Fingertips ``tips_px`` against the annotated ones of a photo.

    Parameters
    ----------
    tips_px : array_like, shape (4, 2) or None
        Index, middle, ring, little fingertip (e.g. landmarks 8, 12, 16, 20 of
        the detector or of the fit); None: no hand (every annotated tip misses).
    annotated_px : array_like, shape (4, 2)
        ``imageN_fingers.csv`` (NaN rows: finger not visible, not counted).
    frets_px : array_like, shape (F, 2)
        ``imageN_frets.csv``.
    """
    ann = np.asarray(annotated_px, float).reshape(-1, 2)
    keep = np.flatnonzero(np.all(np.isfinite(ann), axis=1))
    if tips_px is None:
        err = np.full(len(keep), np.nan)
    else:
        tips = np.asarray(tips_px, float).reshape(-1, 2)
        err = np.linalg.norm(tips[keep] - ann[keep], axis=1)
    half = np.array([half_fret_px(ann[k], frets_px) for k in keep], float)
    return TipAgreement(keep.astype(int), err, half)
