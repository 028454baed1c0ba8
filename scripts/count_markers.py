"""How many landmarks the coloured-marker finder reports on photos that wear no
markers (the real photos) against synthetic photos that do.

This is the evidence behind ``vpcalib.measure.folder.CLEAR_MARKER_LANDMARKS``
(12): below it, ``vpcalib measure --landmarks auto`` asks the learned detector
first, because stray blobs in marker colours (a red shirt, a sunburst finish)
show up as a few "markers" on real photos.

    python scripts/count_markers.py            # real folders + 6 synthetic photos
    python scripts/count_markers.py --n-synth 0

Prints, per folder, the distribution of marker landmarks found (min, median,
max, and how many photos reach the threshold).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"


def counts(paths) -> np.ndarray:
    import cv2

    from vpcalib.photos.landmarks import detect_markers

    out = []
    for p in paths:
        img = cv2.imread(str(p))
        if img is None:
            continue
        out.append(detect_markers(img).n_present)
    return np.asarray(out, int)


def line(name: str, n: np.ndarray, threshold: int) -> str:
    if n.size == 0:
        return f"{name:24s} no photos"
    return (f"{name:24s} {n.size:3d} photos  markers min {n.min():2d}  median {np.median(n):4.1f}  "
            f"max {n.max():2d}  reaching {threshold}: {(n >= threshold).sum()}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-synth", type=int, default=6, help="synthetic chords to render (0: none)")
    args = ap.parse_args(argv)

    from vpcalib.measure.folder import CLEAR_MARKER_LANDMARKS as T

    real = SHARED / "data" / "real"
    if not real.is_dir():
        print(f"{real} not found: the real photos live in ../shared/data/real beside the repo", file=sys.stderr)
        return 2
    print(line("real guitar-photos", counts(sorted((real / "guitar-photos").glob("*.jpg"))), T))
    hands = sorted(p for p in (real / "hand-photos").rglob("*") if p.suffix.lower() in (".jpg", ".png"))
    print(line("real hand-photos", counts(hands), T))
    if args.n_synth > 0:
        from vpcalib.core.chords import load_library
        from vpcalib.core.player import default_player
        from vpcalib.photos.synth import render_synthetic_set

        lib = load_library("builtin")[: args.n_synth]
        with tempfile.TemporaryDirectory() as d:
            render_synthetic_set(default_player(), lib, Path(d) / "p", seed=3, n_board_views=0)
            print(line("synthetic, marked", counts(sorted((Path(d) / "p").glob("chord_*.png"))), T))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
