"""A neck registration scored against the photo's marked frets and strings (the judge of
line detection, :mod:`vpcalib.photos.neck_detect`, on real photos).

One place for the scoring ``scripts/bench_neck.py``, ``scripts/neck_transforms.py`` and the
real-photo tests use:

* each marked fret wire (``fret_edge`` marks, as :func:`~vpcalib.photos.neck_pose.register_points`
  renumbers them: :func:`reference_marks`) mapped into the neck frame by the registration,
  minus where its number puts it, in **local fret spacings** (``fret_errors``);
* each marked string at the nut (``nut_string``), across the neck minus where its number puts
  it, in **string spacings** (the median of their sizes: a mirrored read, whose signed offsets
  cancel, fails it);
* **wrong** (:func:`score_registration`): any marked wire more than :data:`FRET_TOL` of its
  local spacing off, or the strings at the nut more than :data:`STRING_TOL` of a string
  spacing off. A wrong registration reported as good is worse than a refusal.
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.neck_pose import image_to_neck_mm, register_points

#: A marked wire further off than this, in local fret spacings, is a wrong read.
FRET_TOL = 0.25
#: The strings at the nut further off than this (median of the marked strings' offsets, in
#: string spacings) are a wrong read (a string off).
STRING_TOL = 0.5


def reference_marks(points: list, neck: NeckGeometry, image_size=None) -> list:
    """The photo's marks with the fret marks renumbered as
    :func:`~vpcalib.photos.neck_pose.register_points` does (a wire skipped under a finger);
    the marks as given where they do not register."""
    try:
        return register_points(points, neck, image_size=image_size).extra["points"]
    except InputError:
        return list(points)


def fret_errors(reg, marks: list, neck: NeckGeometry) -> np.ndarray:
    """(K,) each marked wire's position along the neck (mapped by ``reg``) minus where its
    number puts it, in local fret spacings."""
    fr = [p for p in marks if p["kind"] == "fret_edge"]
    if not fr:
        return np.zeros(0)
    x = image_to_neck_mm(np.array([p["xy_px"] for p in fr], float), reg)[:, 0]
    n = np.array([int(p["fret"]) for p in fr], float)
    return (x - neck.fret_x(n)) / (neck.fret_x(n) - neck.fret_x(n - 1))


def string_errors(reg, marks: list, neck: NeckGeometry) -> np.ndarray:
    """(S,) each marked string at the nut: across the neck (mapped by ``reg``) minus where its
    number puts it, in string spacings (signed)."""
    nut = [p for p in marks if p["kind"] == "nut_string"]
    if not nut:
        return np.zeros(0)
    y = image_to_neck_mm(np.array([p["xy_px"] for p in nut], float), reg)[:, 1]
    want = np.array([float(neck.string_y(6 - int(p["string"]), 0.0)) for p in nut])
    sp = float(neck.string_y(1, 0.0) - neck.string_y(0, 0.0))
    return (y - want) / sp


def score_registration(reg, marks: list, neck: NeckGeometry) -> dict:
    """``reg`` against ``marks`` (:func:`reference_marks`): ``fret_err`` (K,) local fret
    spacings, ``frets_ok`` (within :data:`FRET_TOL`), ``n_frets``, ``fret_max``, ``string_med``
    (median size, string spacings; NaN with none marked), ``strings_ok`` (True with none
    marked: nothing to check), ``off_by_fret``
    (a wire more than a whole spacing off) and ``wrong`` (module doc)."""
    err = fret_errors(reg, marks, neck)
    s = string_errors(reg, marks, neck)
    s_med = float(np.median(np.abs(s))) if len(s) else float("nan")
    strings_ok = not (s_med >= STRING_TOL)
    fmax = float(np.max(np.abs(err))) if len(err) else 0.0
    return {"fret_err": err, "frets_ok": int(np.sum(np.abs(err) < FRET_TOL)), "n_frets": len(err),
            "fret_max": fmax, "string_med": s_med, "strings_ok": strings_ok,
            "off_by_fret": fmax > 1.0, "wrong": fmax > FRET_TOL or not strings_ok}
