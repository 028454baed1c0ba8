"""Metamorphic benchmark of neck registration with no marks (not a test): the 60 real photos
transformed, line detection run on each copy, its marks mapped through the same transform.

For each photo of ``../shared/data/real/guitar-photos`` and each transform (identity,
rotated 180 deg, rotated 90 deg, darkened x0.5, gamma 1.6 (brighter mid-tones), upscaled so the
long side is ~4000 px, downscaled x0.5, JPEG re-save at quality 70, cropped by 8 % on each
side (skipped where a mark falls outside)), ``register_lines`` runs on the transformed photo
(where it refuses for the treble side alone, again with the detected hand's knuckles, as
``vpcalib measure`` does) and is scored against the photo's marks mapped through the
transform (:mod:`vpcalib.photos.neck_score`, the scoring of ``scripts/bench_neck.py``):
refused / registered right / registered **WRONG** (a marked wire more than a quarter of its
local fret spacing off, or the strings at the nut more than half a string spacing off).

The transforms are those of ``scripts/photo_transforms.py`` (``NECK_SET``; ``--only`` takes
any of its names). Prints a table per transform (photos tried, registered (even / odd-numbered), wrong,
ms/photo of ``register_lines``) and lists the wrong ones. Usage::

    PYTHONPATH=. .venv/bin/python scripts/neck_transforms.py [--procs 2] [--only rot180,dark0.5]
        [--photos image111,image180] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from photo_transforms import NECK_SET, TRANSFORMS, transform_xy  # noqa: E402

SHARED = Path(__file__).resolve().parent.parent.parent / "shared"


def _mapped(marks: list, fn) -> list:
    P = fn(np.array([p["xy_px"] for p in marks], float))
    return [dict(p, xy_px=[float(x), float(y)]) for p, (x, y) in zip(marks, P)]


def _register(img, neck):
    """(reg or None, reason, seconds of line detection) of line detection, retried with the
    detected hand's knuckles after a refusal for the treble side alone (as ``vpcalib measure``;
    the detection not timed)."""
    from vpcalib.core.errors import InputError
    from vpcalib.photos.detector import detect_fretting_hand
    from vpcalib.photos.neck_detect import register_lines_or_with_hand

    spent = [0.0]

    def hand():
        t = time.perf_counter()
        det = detect_fretting_hand(img)
        spent[0] += time.perf_counter() - t
        return None if det is None else det.landmarks.xy_px

    t0 = time.perf_counter()
    try:
        reg, why = register_lines_or_with_hand(img, neck, hand), ""
    except InputError as ex:
        reg, why = None, ex.message
    return reg, why, time.perf_counter() - t0 - spent[0]


def run_photo(job) -> list:
    """Every transform of one photo: a list of result dicts."""
    import cv2

    from vpcalib.core.neck import NeckGeometry
    from vpcalib.photos.neck_score import reference_marks, score_registration

    folder, ph, names = job
    neck = NeckGeometry()
    img = cv2.imread(str(Path(folder) / ph["image"]))
    marks = reference_marks(ph["points"], neck, image_size=ph["image_size"])
    out = []
    for name in names:
        t = TRANSFORMS[name]
        timg = t.image(img)
        tm = _mapped(marks, lambda p, t=t: transform_xy(t, p, (img.shape[1], img.shape[0])))
        P = np.array([p["xy_px"] for p in tm])
        H, W = timg.shape[:2]
        if name == "crop8" and not np.all((P >= 0) & (P <= [W - 1, H - 1])):
            out.append({"image": ph["image"], "transform": name, "status": "skipped"})
            continue
        reg, why, dt = _register(timg, neck)
        r = {"image": ph["image"], "transform": name, "ms": 1e3 * dt, "size": [W, H]}
        if reg is None:
            r.update(status="refused", reason=why)
        else:
            sc = score_registration(reg, tm, neck)
            r.update(status="WRONG" if sc["wrong"] else "right", frets_ok=sc["frets_ok"],
                     n_frets=sc["n_frets"], fret_max=round(sc["fret_max"], 2),
                     string_med=round(sc["string_med"], 2), wires=reg.extra["wires"],
                     side_from=reg.extra.get("side_from"), checks=reg.extra.get("checks"),
                     fret_err=[round(float(x), 2) for x in sc["fret_err"]])
        out.append(r)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated transforms (default: all)")
    ap.add_argument("--photos", default="", help="comma-separated photo stems (default: all 60)")
    ap.add_argument("--json", default="", help="write every result here")
    ap.add_argument("--shared", default=str(SHARED))
    args = ap.parse_args()

    from vpcalib.photos.neck_csv import read_csv_folder

    folder = Path(args.shared) / "data" / "real" / "guitar-photos"
    doc = read_csv_folder(folder)
    names = tuple(t for t in (args.only.split(",") if args.only else NECK_SET))
    bad = [t for t in names if t not in TRANSFORMS]
    if bad:
        ap.error(f"unknown transform(s) {', '.join(bad)}: choose from {', '.join(TRANSFORMS)}")
    want = set(args.photos.split(",")) if args.photos else None
    photos = [ph for ph in doc["photos"] if want is None or Path(ph["image"]).stem in want]
    # the big photos first (the pool's tail is then short)
    photos.sort(key=lambda ph: -ph["image_size"][0] * ph["image_size"][1])
    jobs = [(str(folder), ph, names) for ph in photos]
    t0 = time.perf_counter()
    if args.procs > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(args.procs) as pool:
            res = [r for rs in pool.imap_unordered(run_photo, jobs) for r in rs]
    else:
        res = [r for j in jobs for r in run_photo(j)]
    wall = time.perf_counter() - t0
    even = lambda r: int(re.findall(r"\d+", r["image"])[0]) % 2 == 0  # noqa: E731
    print("| transform | photos | registered (even / odd) | right | WRONG | refused | ms/photo median (max) |")
    print("|---|---|---|---|---|---|---|")
    for name in names:
        rs = [r for r in res if r["transform"] == name and r["status"] != "skipped"]
        reg = [r for r in rs if r["status"] in ("right", "WRONG")]
        ms = [r["ms"] for r in rs] or [float("nan")]
        n_e = sum(even(r) for r in reg)
        print(f"| {name} | {len(rs)} | {len(reg)} ({n_e} / {len(reg) - n_e}) | "
              f"{sum(r['status'] == 'right' for r in reg)} | {sum(r['status'] == 'WRONG' for r in reg)} | "
              f"{len(rs) - len(reg)} | {np.median(ms):.0f} ({np.max(ms):.0f}) |")
    ok = [r for r in res if r["status"] in ("right", "WRONG")]
    print(f"marks within 1/4 fret spacing on the registered copies: {sum(r['frets_ok'] for r in ok)}/"
          f"{sum(r['n_frets'] for r in ok)}; {time.perf_counter() - t0:.0f} s wall ({wall:.0f} s the runs)")
    wrong = sorted((r for r in res if r["status"] == "WRONG"), key=lambda r: (r["transform"], r["image"]))
    print(f"WRONG registrations: {len(wrong)}")
    for r in wrong:
        print(f"  {r['transform']:9s} {r['image']:13s} wires {r['wires']} fret errors {r['fret_err']} "
              f"(spacings) strings at the nut {r['string_med']} (string spacings) side from {r['side_from']} "
              f"checks {r['checks']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
