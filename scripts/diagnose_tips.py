"""Why do fitted fingertips miss the annotated ones on the real guitar photos? (issue 17)

Runs ``vpcalib measure DIR --landmarks detector`` as the test does (neck from the
marked frets and strings, focal length fitted), then, per annotated fingertip of
``../shared/data/real/guitar-photos/``, compares the DETECTED tip (the detector's
point, ``observed_px``) and the FITTED one (the fit's reprojection,
``landmarks_px``) with the annotation, in units of the local fret spacing
(:mod:`vpcalib.measure.tip_agreement`), and sorts each miss (> half a fret) into
one cause:

* ``no hand``: the photo has no fitted hand (detector found none or the fit failed);
* ``neighbour``: the detected tip lies within half a fret of ANOTHER finger's
  annotated tip (a finger swap / shift: index on middle's place, ring and little merged);
* ``fit pulled``: the detected tip is within half a fret, the fitted one is not;
* ``detector near``: detected tip between 0.5 and 1 fret off (and not a neighbour);
* ``detector far``: detected tip >= 1 fret off, on no neighbour's place (a finger
  placed elsewhere, often one hidden behind the neck);
* (and ``fit fixed``: detected missed, fitted within: counted apart, not a miss).

Prints a table of misses and the counts by cause; with ``--overlays DIR``
writes debug images (annotated tips green, detected red, fitted blue) there
(under /tmp, never into the repo)::

    PYTHONPATH=. .venv/bin/python scripts/diagnose_tips.py [--shared ../shared] [--overlays /tmp/tips]
"""
from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import numpy as np

from vpcalib.measure.folder import MeasureOptions, measure_folder
from vpcalib.measure.tip_agreement import half_fret_px
from vpcalib.photos.detector import FINGER_TIPS
from vpcalib.photos.neck_csv import read_xy_csv

FINGERS = ("index", "middle", "ring", "little")


def _number(p: Path) -> int:
    return int("".join(c for c in p.stem if c.isdigit()) or 0)


def classify(det_tips, fit_tips, ann, frets) -> list[dict]:
    """One row per annotated tip of a photo: finger, errors (fret spacings), cause.

    Parameters
    ----------
    det_tips, fit_tips : (4, 2) float or None
        Detected and fitted index..little tips, OpenCV (x, y) px (None: no fitted hand).
    ann : (4, 2) float, NaN rows for fingers not visible
    frets : (F, 2) float
    """
    rows = []
    for i in np.flatnonzero(np.all(np.isfinite(ann), axis=1)):
        half = half_fret_px(ann[i], frets)
        row = {"finger": FINGERS[i], "half_px": half}
        if fit_tips is None or not np.isfinite(half):
            row.update(det=np.nan, fit=np.nan, cause="no hand" if fit_tips is None else "no frets")
            rows.append(row)
            continue
        # NaN: the detected point was dropped (outside the image): counted as far
        ed = float(np.nan_to_num(np.linalg.norm(det_tips[i] - ann[i]), nan=np.inf)) / (2 * half)
        ef = float(np.linalg.norm(fit_tips[i] - ann[i])) / (2 * half)
        others = [j for j in range(4) if j != i and np.all(np.isfinite(ann[j]))]
        nb = [FINGERS[j] for j in others if np.linalg.norm(det_tips[i] - ann[j]) <= half]
        if ef <= 0.5:
            cause = "ok" if ed <= 0.5 else "fit fixed"
        elif ed <= 0.5:
            cause = "fit pulled"
        elif nb:
            cause = "neighbour"
        elif ed < 1.0:
            cause = "detector near"
        else:
            cause = "detector far"
        row.update(det=ed, fit=ef, cause=cause, on=",".join(nb))
        rows.append(row)
    return rows


def overlay(path: Path, out: Path, ann, det_tips, fit_tips, frets) -> None:
    import cv2

    img = cv2.imread(str(path))
    for f in frets:
        if np.all(np.isfinite(f)):
            cv2.circle(img, tuple(int(v) for v in f), 2, (0, 255, 255), -1)
    for i in range(4):
        if np.all(np.isfinite(ann[i])):
            cv2.circle(img, tuple(int(v) for v in ann[i]), 4, (0, 255, 0), -1)
            cv2.putText(img, "IMRL"[i], tuple(int(v) + 4 for v in ann[i]), 0, 0.4, (0, 255, 0), 1)
        for pts, col in ((det_tips, (0, 0, 255)), (fit_tips, (255, 0, 0))):
            if pts is not None and np.all(np.isfinite(pts[i])):
                cv2.circle(img, tuple(int(v) for v in pts[i]), 3, col, 1)
                cv2.putText(img, "imrl"[i], tuple(int(v) - 10 for v in pts[i]), 0, 0.35, col, 1)
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / (path.stem + ".png")), img)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    ap.add_argument("--sigma-px", type=float, default=None, help="default: measure's (per photo)")
    ap.add_argument("--overlays", default=None, help="folder for debug overlays (under /tmp)")
    ap.add_argument("--quiet", action="store_true", help="counts only, no per-tip table")
    args = ap.parse_args()
    root = Path(args.shared) / "data" / "real" / "guitar-photos"
    t0 = time.perf_counter()
    doc = measure_folder(root, None, MeasureOptions(landmarks="detector", sigma_px=args.sigma_px))
    print(f"measure: {time.perf_counter() - t0:.0f} s")
    by = {ph["image"]: ph for ph in doc["photos"]}
    counts = {"even": Counter(), "odd": Counter()}
    moved = []          # |fitted - detected| tip, fret spacings
    for p in sorted(root.glob("*.jpg"), key=_number):
        ph = by[p.name]
        ann = read_xy_csv(p.with_name(p.stem + "_fingers.csv"))
        frets = read_xy_csv(p.with_name(p.stem + "_frets.csv"))
        det = fit = None
        if ph["status"] == "ok":
            det = np.array([ph["observed_px"][k] or (np.nan, np.nan) for k in FINGER_TIPS], float)
            fit = np.array(ph["landmarks_px"])[list(FINGER_TIPS)]
        rows = classify(det, fit, ann, frets)
        if fit is not None:
            for i, r in zip(np.flatnonzero(np.all(np.isfinite(ann), axis=1)), rows):
                if np.all(np.isfinite(det[i])) and np.isfinite(r["half_px"]):
                    moved.append(float(np.linalg.norm(fit[i] - det[i])) / (2 * r["half_px"]))
        half = "odd" if _number(p) % 2 else "even"
        for r in rows:
            counts[half][r["cause"]] += 1
            if r["cause"] not in ("ok",) and not args.quiet:
                print(f"  {p.name:12s} {r['finger']:7s} det {r['det']:4.1f} fit {r['fit']:4.1f} frets "
                      f"{r['cause']}{' (on ' + r['on'] + ')' if r.get('on') else ''}"
                      f"{'' if ph['status'] == 'ok' else ': ' + ph.get('message', '')[:70]}")
        if args.overlays:
            overlay(p, Path(args.overlays), ann, det, fit, frets)
    for half, c in counts.items():
        n = sum(c.values())
        print(f"{half}: {n} tips; " + ", ".join(f"{k} {v}" for k, v in c.most_common())
              + f"; fitted within {100 * (c['ok'] + c['fit fixed']) / n:.0f} %")
    moved = np.array(moved)
    print(f"fitted tip within 0.1 fret spacing of the detected one: {int(np.sum(moved <= 0.1))} of {len(moved)} "
          f"annotated tips on fitted photos (median {np.median(moved):.3f}, max {np.max(moved):.2f})")
    c = counts["even"] + counts["odd"]
    n = sum(c.values())
    print(f"all: {n} tips; " + ", ".join(f"{k} {v}" for k, v in c.most_common())
          + f"; fitted within {100 * (c['ok'] + c['fit fixed']) / n:.0f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
