"""The strings' convergence against the marked frets' perspective, on the 60 real guitar photos
(not a test; the figure behind ``vpcalib.photos.neck_numbering.PERSPECTIVE_TOL``).

Per photo: the marked wires numbered 1, 2, ... from the marked nut (a photo whose marks skip a
hidden wire is numbered wrong here: its scale ratio comes out implausible, under 0.65), the 1-D
projective map of the fret positions fitted to them (their scale ratio rho), the band's width
growth from the nut to the last marked wire that rho implies (the board's own growth times
sqrt(rho)), and the growth the string segments show (:func:`~vpcalib.photos.neck_wires.string_convergence`
on line detection's band); the log of measured over implied. Usage::

    PYTHONPATH=. .venv/bin/python scripts/neck_convergence.py
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parent.parent.parent / "shared"


def main() -> None:
    import cv2

    from vpcalib.core.errors import InputError
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.photos import neck_detect
    from vpcalib.photos.neck_csv import read_xy_csv
    from vpcalib.photos.neck_numbering import MIN_SCALE_RATIO, fit_1d
    from vpcalib.photos.neck_wires import string_convergence

    neck = NeckGeometry()
    folder = SHARED / "data" / "real" / "guitar-photos"
    misfits = []
    for p in sorted(folder.glob("image*.jpg"), key=lambda q: int(q.stem[len("image"):])):
        img = cv2.imread(str(p))
        s = min(1.0, neck_detect.WORK_SIDE_PX / max(img.shape[:2]))
        small = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img
        try:
            gray, seg, e, nrm, band, _ = neck_detect._axes(small, {})
        except InputError as ex:
            print(f"{p.stem:<9} no band: {ex.message}")
            continue
        frets = read_xy_csv(p.with_name(p.stem + "_frets.csv"))
        nut = read_xy_csv(p.with_name(p.stem + "_strings.csv"))
        frets, nut = frets[frets[:, 0] >= 0] * s, nut[nut[:, 0] >= 0] * s
        if len(frets) < 3 or len(nut) < 2:
            print(f"{p.stem:<9} too few marks")
            continue
        u_nut, u_frets = float(np.mean(nut @ e)), frets @ e
        sgn = 1.0 if u_frets[-1] > u_nut else -1.0
        x = np.concatenate([[0.0], neck.fret_x(np.arange(1, len(frets) + 1))])
        _, _, c = fit_1d(x, sgn * np.concatenate([[u_nut], u_frets]))
        rho = ((c * x[0] + 1.0) / (c * x[-1] + 1.0)) ** 2
        implied = float(neck.half_width(x[-1]) / neck.half_width(x[0])) * math.sqrt(rho)
        widths = string_convergence(seg, e, nrm, band, gray.shape)
        if widths is None:
            print(f"{p.stem:<9} rho {rho:.2f}: too few string segments")
            continue
        measured = widths(u_nut, float(u_frets[-1]))
        m = math.log(max(measured, 1e-6) / implied)
        note = "  (marks skip a wire?)" if rho < MIN_SCALE_RATIO else ""
        print(f"{p.stem:<9} wires {len(frets):>2}  rho {rho:.2f}  width growth implied {implied:.3f} "
              f"measured {measured:.3f}  log misfit {m:+.3f}{note}")
        if rho >= MIN_SCALE_RATIO:
            misfits.append(m)
    a = np.abs(misfits)
    print(f"{len(a)} photos numbered plausibly by their marks: |log misfit| median {np.median(a):.3f}, "
          f"<= 0.08 on {int(np.sum(a <= 0.08))}, <= 0.1 on {int(np.sum(a <= 0.1))}, max {a.max():.3f}")


if __name__ == "__main__":
    main()
