"""Tip is not press point: the pad of the distal segment (see :mod:`vpcalib.measure.locate`).

A fingertip landmark marks the END of the finger; the string is pressed by the
pad, about a fingertip radius back along the distal segment.
"""
from __future__ import annotations

import numpy as np

#: Tip end -> pad contact, along the distal segment, mm: measured on the real
#: annotated photos (docs/neck.md, :mod:`vpcalib.measure.locate`).
PAD_BACK_MM = 3.0
#: Uncertainty of the pad offset model on the string plane, mm (1 sigma). The measured
#: interquartile range (0.5 string spacings, about 3.5 mm, / 1.35 = 2.6 mm) misses the
#: tails (barres, slanted fingers); 3.5 mm was chosen among 2.0 / 2.6 / 3.5 on the
#: even-numbered real photos for the joint chord decode (scripts/diagnose_chords.py).
PAD_SD_MM = 3.5


def pad_point_mm(tip_mm, dip_mm, back_mm: float = PAD_BACK_MM) -> np.ndarray:
    """The pad of a distal segment: ``back_mm`` from the tip towards the DIP.

    Parameters
    ----------
    tip_mm, dip_mm : (..., 3) or (..., 2) array_like, mm

    Returns
    -------
    ndarray, the shape of ``tip_mm``
    """
    tip = np.asarray(tip_mm, float)
    d = np.asarray(dip_mm, float) - tip
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return tip + back_mm * d / np.where(n > 1e-9, n, 1.0)
