"""How much a greyscale photo loses: the hand detector on the real guitar photos, in colour and grey.

    python scripts/greyscale_photos.py            # detect_fretting_hand as measure runs it
    python scripts/greyscale_photos.py --first    # MediaPipe's first pass alone (no retries, one pass)

Prints the photos with a hand found in colour and in grey, and those lost in grey
(docs/measure.md quotes it; measure warns of a grey photo: GREYSCALE_WARNING).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vpcalib.photos.detector import detect_fretting_hand  # noqa: E402
from vpcalib.photos.image_io import list_images, read_image  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(ROOT.parent / "shared"))
    ap.add_argument("--first", action="store_true", help="MediaPipe's first pass alone")
    args = ap.parse_args()
    kw = {"retries": False, "tta": 1} if args.first else {}
    files = list_images(Path(args.shared) / "data" / "real" / "guitar-photos")
    n_colour = n_grey = 0
    lost = []
    for f in files:
        img = read_image(f)
        grey = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        c = detect_fretting_hand(img, **kw) is not None
        g = detect_fretting_hand(grey, **kw) is not None
        n_colour, n_grey = n_colour + c, n_grey + g
        if c and not g:
            lost.append(f.name)
    what = "MediaPipe's first pass" if args.first else "detect_fretting_hand (measure's detection)"
    print(f"{what}: hand found in colour {n_colour}/{len(files)}, in grey {n_grey}/{len(files)}; "
          f"lost in grey: {', '.join(lost) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
