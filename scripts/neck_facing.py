"""Does the neck's pose see the board's face? (``neck_pose.board_facing``; docs/measure.md)

For every real guitar photo of ``../shared/data/real/guitar-photos`` whose marked frets and
strings register (``register_points``, a 28 mm-equivalent camera), prints the range of
``board_facing`` for the marks as they are and for the same marks mirrored left-right (a
left-handed guitar), and how many registered::

    PYTHONPATH=. .venv/bin/python scripts/neck_facing.py [--shared ../shared]
"""
from __future__ import annotations

import argparse
from pathlib import Path

from vpcalib.core.errors import InputError
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.intrinsics import camera_from_focal_35mm
from vpcalib.photos.image_io import read_image
from vpcalib.photos.neck_csv import csv_photo_points
from vpcalib.photos.neck_pose import board_facing, register_points


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    args = ap.parse_args()
    root = Path(args.shared) / "data" / "real" / "guitar-photos"
    neck = NeckGeometry()
    got = {"as marked": [], "mirrored": []}
    for p in sorted(root.glob("image*.jpg"), key=lambda p: int(p.stem[5:])):
        h, w = read_image(p).shape[:2]
        cam = camera_from_focal_35mm(28.0, (w, h))
        pts, _ = csv_photo_points(p)
        for name, q in (("as marked", pts),
                        ("mirrored", [dict(d, xy_px=[w - 1 - d["xy_px"][0], d["xy_px"][1]]) for d in pts])):
            try:
                got[name].append(board_facing(register_points(q, neck, cam, where=p.name).pose))
            except InputError:
                pass
    for name, v in got.items():
        print(f"{name}: {len(v)} registered, board_facing {min(v):.2f} to {max(v):.2f}, "
              f"{sum(x > 0 for x in v)} facing the camera")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
