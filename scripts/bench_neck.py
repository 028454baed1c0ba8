"""Benchmark: neck registration + locate, ms per photo, on the real folders (not a test).

For ``../shared/data/real/guitar-photos`` (marked frets and strings, annotated
fingertips), times per photo, the photo already read:

* ``register_points`` with the default model (auto: fitted-focal pinhole only where
  it fits as well as the free homography) and with ``model="homography"``;
* ``refine_with_strings`` (refit to the strings seen in the photo) on the result;
* ``locate_tips`` (press points, (string, fret), confidence) on the result;

and prints ms/photo (median, mean), the registered count and the chord-set
agreement. ``../shared/data/real/hand-photos`` has no neck marks: each photo is
counted as refused (nothing to register), which the script reports too.
Usage::

    .venv/bin/python scripts/bench_neck.py [--repeat 3]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parent.parent.parent / "shared"))
    args = ap.parse_args()

    import cv2

    from vpcalib.core.chords import load_library
    from vpcalib.core.errors import InputError
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.measure.locate import locate_tips, match_chord
    from vpcalib.photos.neck_csv import is_csv_folder, read_csv_folder
    from vpcalib.photos.neck_lines import refine_with_strings
    from vpcalib.photos.neck_pose import register_points

    real = Path(args.shared) / "data" / "real"
    neck = NeckGeometry()
    lib = load_library(Path(args.shared) / "data" / "chords-db" / "guitar.json")
    g = real / "guitar-photos"
    doc = read_csv_folder(g)
    images = {ph["image"]: cv2.imread(str(g / ph["image"]), cv2.IMREAD_GRAYSCALE) for ph in doc["photos"]}
    for model, refine in (("auto", True), ("auto", False), ("homography", True), ("homography", False)):
        ms_reg, ms_loc, n_ok, n_match, n_lab = [], [], 0, 0, 0
        for ph in doc["photos"]:
            best_r = best_l = np.inf
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                try:
                    reg = register_points(ph["points"], neck, image_size=ph["image_size"], model=model)
                    if refine:
                        reg = refine_with_strings(images[ph["image"]], reg, neck, reg.extra["points"])
                except InputError:
                    reg = None
                t1 = time.perf_counter()
                loc = locate_tips(doc["_fingertips"][ph["image"]], reg, neck) if reg is not None else None
                t2 = time.perf_counter()
                best_r, best_l = min(best_r, t1 - t0), min(best_l, t2 - t1)
            ms_reg.append(1e3 * best_r)
            if reg is None:
                continue
            n_ok += 1
            ms_loc.append(1e3 * best_l)
            pos = [p for p in lib if p.name == doc["_labels"].get(ph["image"])]
            if pos:
                n_lab += 1
                n_match += match_chord(loc, pos) is not None
        tot = np.array(ms_reg[:len(ms_loc)]) + np.array(ms_loc) if ms_loc else np.array([0.0])
        print(f"guitar-photos, marks, model {model}{'+strings' if refine else ''}: registered {n_ok}/{len(doc['photos'])}; "
              f"register {np.median(ms_reg):.1f} ms median ({np.mean(ms_reg):.1f} mean), "
              f"locate {np.median(ms_loc):.2f} ms median; register+locate {np.median(tot):.1f} ms median, "
              f"{tot.max():.1f} max; chord-set agreement {n_match}/{n_lab} = {100 * n_match / max(n_lab, 1):.0f} %")
    h = real / "hand-photos"
    for sub in sorted(p for p in h.iterdir() if p.is_dir()):
        n = len(list(sub.glob("*.jpg")))
        print(f"hand-photos/{sub.name}: {n} photos, "
              f"{'marks found' if is_csv_folder(sub) else 'no neck marks: every photo refused (nothing to register)'}")


if __name__ == "__main__":
    main()
