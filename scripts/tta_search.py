"""Which test-time-augmentation crops and which fusion? (issue 17; results in docs/measure.md)

For each of the 60 real guitar photos of ``../shared/data/real/guitar-photos/`` whose first
pass (with its retries) finds a hand, runs MediaPipe's landmark model alone on 40 tracking
crops around it (:func:`vpcalib.photos.detector.landmark_roi_variant`: scales 1.7, 2.0, 2.4,
2.8, mirrored or not, turned -20, -10, 0, 10, 20 degrees), then scores the DETECTED fingertips
within half a fret spacing (even / odd / all annotated tips) of: each crop alone, every triple
fused by the median (best 8 by the even photos), greedy sets of up to 7 for the median, the
per-point geometric median and the medoid pass, and the adaptive rule of
:func:`~vpcalib.photos.detector.tta_detection` (a third pass only where two disagree) for a few
orders. The fitted tips need ``vpcalib measure`` (scripts/diagnose_tips.py)::

    PYTHONPATH=. .venv/bin/python scripts/tta_search.py [--shared ../shared]
"""
from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from vpcalib.measure.tip_agreement import half_fret_px
from vpcalib.photos import detector as D
from vpcalib.photos.neck_csv import read_xy_csv

T = list(D.FINGER_TIPS)
PASSES = [(s, m, t) for s in (1.7, 2.0, 2.4, 2.8) for m in (True, False) for t in (-20, -10, 0, 10, 20)]


def _number(p: Path) -> int:
    return int("".join(c for c in p.stem if c.isdigit()) or 0)


def collect(root: Path):
    """(first (N, 21, 2), passes (N, P, 21, 2), annotated tips (N, 4, 2), half fret (N, 4), numbers (N,));
    NaN where no hand / no pass near the first hand / not annotated."""
    import cv2

    paths = sorted(root.glob("*.jpg"), key=_number)
    det = D.MediaPipeDetector()
    n = len(paths)
    first = np.full((n, 21, 2), np.nan)
    xs = np.full((n, len(PASSES), 21, 2), np.nan)
    ann = np.full((n, 4, 2), np.nan)
    half = np.full((n, 4), np.nan)
    for i, p in enumerate(paths):
        a = read_xy_csv(p.with_name(p.stem + "_fingers.csv"))
        frets = read_xy_csv(p.with_name(p.stem + "_frets.csv"))
        ann[i] = a
        for k in range(4):
            if np.all(np.isfinite(a[k])):
                half[i, k] = half_fret_px(a[k], frets)
        img = cv2.imread(str(p))
        h, w = img.shape[:2]
        d0 = D.detect_fretting_hand(img, tta=0)
        if d0 is None:
            continue
        first[i] = d0.landmarks.xy_px
        down = D.first_variant((w, h))
        work = img if down is None else down.apply(img)
        xy0 = d0.landmarks.xy_px if down is None else down.forward(d0.landmarks.xy_px)
        c0 = d0.landmarks.xy_px.mean(0)
        for j, (s, m, t) in enumerate(PASSES):
            v = D.landmark_roi_variant(xy0, s, mirrored=m, turn_deg=t)
            got = [D.map_detection_back(f, v) for f in det.detect_crop(v.apply(work))]
            if down is not None:
                got = [D.map_detection_back(f, down) for f in got]
            if got and np.linalg.norm(got[0].landmarks.xy_px.mean(0) - c0) < 0.5 * d0.diagonal_px:
                xs[i, j] = got[0].landmarks.xy_px
    return first, xs, ann, half, np.array([_number(p) for p in paths])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    args = ap.parse_args()
    first, xs, ann, half, num = collect(Path(args.shared) / "data" / "real" / "guitar-photos")
    valid = np.all(np.isfinite(ann), axis=2)
    even, odd = (num % 2 == 0)[:, None] & valid, (num % 2 == 1)[:, None] & valid

    def score(tips) -> tuple:
        e = np.nan_to_num(np.linalg.norm(tips - ann, axis=2), nan=np.inf)
        w = e <= np.nan_to_num(half, nan=-1.0)
        return int(w[even].sum()), int(w[odd].sum()), int(w[valid].sum())

    def fuse(sel, how="median"):
        p = xs[:, list(sel)][:, :, T]
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                if how == "median":
                    out = np.nanmedian(p, 1)
                elif how == "gmed":           # per point, Weiszfeld's geometric median
                    out = np.nanmedian(p, 1)
                    for _ in range(30):
                        inv = 1.0 / np.maximum(np.linalg.norm(p - out[:, None], axis=-1), 1e-3)[..., None]
                        out = np.nansum(p * inv, 1) / np.nansum(np.where(np.isfinite(p), inv, 0.0), 1)
                else:                         # medoid: the pass closest to the others
                    ok = np.all(np.isfinite(p), axis=(2, 3))
                    d = np.nansum(np.linalg.norm(p[:, :, None] - p[:, None], axis=-1), axis=-1)
                    d = np.where(ok[:, None, :] & ok[:, :, None], d, 0.0).sum(2)
                    out = p[np.arange(len(p)), np.argmin(np.where(ok, d, np.inf), 1)]
        return np.where(np.isfinite(out), out, first[:, T])

    def adaptive(sel, agree=D.TTA_AGREE_FRAC):
        out, runs = first[:, T].copy(), []
        for i in np.flatnonzero(np.all(np.isfinite(first), axis=(1, 2))):
            d = float(np.hypot(*np.ptp(first[i], 0)))
            found, k = [], 0
            for j in sel:
                if len(found) >= 2:
                    tp = np.asarray(found)[:, T]
                    if np.linalg.norm(tp[:, None] - tp[None], axis=-1).max() <= agree * d:
                        break
                k += 1
                if np.all(np.isfinite(xs[i, j])):
                    found.append(xs[i, j])
            runs.append(k)
            if found:
                out[i] = np.median(np.asarray(found), 0)[T]
        return score(out), float(np.mean(runs))

    print(f"annotated tips: even {even.sum()}, odd {odd.sum()}; within half a fret as (even, odd, all)")
    print("first pass alone", score(first[:, T]))
    for sc, s in sorted(((score(fuse([j])), PASSES[j]) for j in range(len(PASSES))), reverse=True)[:10]:
        print("  one crop", s, sc)
    for how in ("median", "gmed", "medoid"):
        res = sorted(((score(fuse(s, how)), s) for s in itertools.combinations(range(len(PASSES)), 3)),
                     key=lambda t: -t[0][0])
        for sc, s in res[:8]:
            print(f"  {how} triple", [PASSES[j] for j in s], sc)
        sel: list = []
        for _ in range(7):
            best = max((score(fuse(sel + [j], how)), j) for j in range(len(PASSES)) if j not in sel)
            sel.append(best[1])
            print(f"  {how} greedy {len(sel)}", best[0], [PASSES[j] for j in sel])
    orders = {"default (TTA_PASSES)": list(D.TTA_PASSES[:3]),
              "turned": [(2.4, True, -10), (2.0, True, 10), (2.8, True, -10)]}
    for name, order in orders.items():
        sc, runs = adaptive([PASSES.index(tuple(o)) for o in order])
        print(f"  adaptive {name} {order}: {sc}, {runs:.2f} passes a hand")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
