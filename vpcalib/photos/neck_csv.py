"""Import marked neck points and fingertips from the common CSV layout.

The layout of the UCCS-UB guitar dataset (and of ``../shared/data/real/guitar-photos/``),
one photo ``imageN.jpg`` with, beside it:

* ``imageN_frets.csv``: one ``x,y`` row per fret wire, from wire 1 (the nut is not
  marked) towards the body, each where the wire meets the **6th-string (bass) edge**
  of the fingerboard; a wire hidden under a finger may be missing (the
  registration then renumbers, see :func:`vpcalib.photos.neck_pose.register_points`);
* ``imageN_strings.csv``: 6 rows ``x,y``: strings 6, 5, ... 1 where they cross the nut;
* ``imageN_fingers.csv`` (optional): 4 rows, the index, middle, ring and little
  fingertip (the END of the fingertip as seen, not the press point);
* ``labels.json`` (optional): ``{"imageN.jpg": chord name}``.

``-1,-1`` marks a point that is not visible. Pixel coordinates are OpenCV (x, y).
A mark repeating the previous one (within :data:`REPEAT_PX`) is dropped with a note.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_text
from vpcalib.photos.image_io import list_images, try_read_image

#: A fret mark within this distance (px) of the previous one is a repeated mark.
REPEAT_PX = 1.0
FINGER_NAMES = ("index", "middle", "ring", "little")


def read_xy_csv(path: Path, rows: int | None = None) -> np.ndarray:
    """(N, 2) float64 rows of a CSV of ``x,y``; NaN for ``-1,-1``. The text is read as every
    text file is (:func:`vpcalib.core.io.read_text`: a byte-order mark dropped, a missing,
    binary or non-UTF-8 file refused with a one-line reason)."""
    text = read_text(path, "CSV of x,y rows")
    try:
        a = np.loadtxt(io.StringIO(text), delimiter=",", ndmin=2, dtype=float)
    except (ValueError, OSError) as e:
        raise InputError(f"not a CSV of x,y rows ({str(e).splitlines()[0][:80]})", path=str(path)) from None
    if a.size == 0:
        a = np.zeros((0, 2))
    if a.ndim != 2 or a.shape[1] != 2:
        raise InputError(f"expected 2 columns x,y, got {a.shape[1]}", path=str(path),
                         fix="one 'x,y' row per point, -1,-1 where not visible")
    if rows is not None and a.shape[0] != rows:
        raise InputError(f"expected {rows} rows, got {a.shape[0]}", path=str(path),
                         fix=f"{rows} rows 'x,y', -1,-1 where not visible")
    a = a.copy()
    a[np.all(a == -1.0, axis=1)] = np.nan
    return a


def csv_photo_points(image: Path) -> tuple:
    """Marked points of one photo in the neck_points layout.

    Returns
    -------
    (points list of dict, notes list of str)
    """
    stem = image.with_suffix("")
    frets = read_xy_csv(Path(f"{stem}_frets.csv"))
    strings = read_xy_csv(Path(f"{stem}_strings.csv"), 6)
    pts, notes, prev = [], [], None
    for k, (x, y) in enumerate(frets):
        if not np.isfinite(x):
            continue
        if prev is not None and np.hypot(x - prev[0], y - prev[1]) <= REPEAT_PX:
            notes.append(f"fret mark {k + 1} repeats the previous one; dropped")
            continue
        prev = (x, y)
        pts.append({"kind": "fret_edge", "fret": k + 1, "edge": "bass", "xy_px": [float(x), float(y)]})
    for k, (x, y) in enumerate(strings):
        if np.isfinite(x):
            pts.append({"kind": "nut_string", "string": 6 - k, "xy_px": [float(x), float(y)]})
    return pts, notes


def csv_fingertips(image: Path) -> np.ndarray | None:
    """(4, 2) fingertip ends (index..little, NaN where not visible), or None without a file."""
    p = Path(f"{image.with_suffix('')}_fingers.csv")
    return read_xy_csv(p, 4) if p.exists() else None


def is_csv_folder(folder) -> bool:
    """Whether ``folder`` holds photos in the CSV layout (some ``*_frets.csv``)."""
    p = Path(folder)
    return p.is_dir() and any(p.glob("*_frets.csv"))


def read_csv_folder(folder) -> dict:
    """A folder in the CSV layout as a ``vpcalib.neck_points`` document.

    Returns
    -------
    dict
        The neck_points document (``photos[*]``: image path relative to the
        folder, ``image_size``, ``points``; ``notes`` where marks were dropped),
        plus the key ``"_fingertips"`` ({image: (4, 2) ndarray}), which is not part of the
        file format. (The folder's ``labels.json``: ``vpcalib.measure.read_labels``.)
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("no such folder", path=str(folder))
    photos, tips = [], {}
    by_stem = {}
    for q in list_images(folder):                 # listed once, not once per marks file
        by_stem.setdefault(q.stem, q)
    for fr in sorted(folder.glob("*_frets.csv"), key=lambda p: (len(p.name), p.name)):
        stem = fr.name[: -len("_frets.csv")]
        img = by_stem.get(stem)
        if img is None:
            raise InputError(f"no photo for {fr.name}", path=str(fr), fix=f"put {stem}.jpg beside it")
        pts, notes = csv_photo_points(img)
        ph = {"image": img.name, "points": pts}
        im = try_read_image(img, "gray")[0]
        if im is not None:
            ph["image_size"] = [int(im.shape[1]), int(im.shape[0])]
        if notes:
            ph["message"] = "; ".join(notes)
        photos.append(ph)
        t = csv_fingertips(img)
        if t is not None:
            tips[img.name] = t
    if not photos:
        raise InputError("no *_frets.csv in the folder", path=str(folder))
    return {"format": "vpcalib.neck_points", "version": 1, "photos": photos, "_fingertips": tips}
