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

Prints a table per transform (photos tried, registered (even / odd-numbered), wrong,
ms/photo of ``register_lines``) and lists the wrong ones. Usage::

    PYTHONPATH=. .venv/bin/python scripts/neck_transforms.py [--procs 2] [--only rot180,dark]
        [--photos image111,image180] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parent.parent.parent / "shared"
#: The crop: this fraction of each side cut off.
CROP = 0.08
#: The upscale: the long side brought to this, px.
UP_SIDE = 4000


def _resize(img, s: float, interp):
    import cv2

    out = cv2.resize(img, None, fx=s, fy=s, interpolation=interp)
    sx, sy = out.shape[1] / img.shape[1], out.shape[0] / img.shape[0]
    return out, lambda p: np.column_stack([(p[:, 0] + 0.5) * sx - 0.5, (p[:, 1] + 0.5) * sy - 0.5])


def _gamma(img, g: float):
    lut = np.clip(np.round(255.0 * (np.arange(256) / 255.0) ** (1.0 / g)), 0, 255).astype(np.uint8)
    return lut[img]


def transform(name: str, img):
    """``(image, map)`` of ``img`` under the transform ``name``: ``map`` (N, 2) px -> (N, 2) px
    of the transformed photo; ``None`` for a transform not defined on this photo."""
    import cv2

    h, w = img.shape[:2]
    same = lambda p: p  # noqa: E731
    if name == "identity":
        return img, same
    if name == "rot180":
        return np.ascontiguousarray(img[::-1, ::-1]), lambda p: np.column_stack([w - 1 - p[:, 0], h - 1 - p[:, 1]])
    if name == "rot90":         # clockwise
        return cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE), lambda p: np.column_stack([h - 1 - p[:, 1], p[:, 0]])
    if name == "dark0.5":
        return np.round(img * 0.5).astype(np.uint8), same
    if name == "gamma1.6":
        return _gamma(img, 1.6), same
    if name == "up4000":
        return _resize(img, UP_SIDE / max(h, w), cv2.INTER_CUBIC)
    if name == "down0.5":
        return _resize(img, 0.5, cv2.INTER_AREA)
    if name == "jpeg70":
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 70])
        return cv2.imdecode(buf, cv2.IMREAD_COLOR), same
    if name == "crop8":
        x0, y0 = int(round(CROP * w)), int(round(CROP * h))
        return img[y0:h - y0, x0:w - x0].copy(), lambda p: p - [x0, y0]
    raise ValueError(name)


TRANSFORMS = ("identity", "rot180", "rot90", "dark0.5", "gamma1.6", "up4000", "down0.5", "jpeg70", "crop8")


def _mapped(marks: list, fn) -> list:
    P = fn(np.array([p["xy_px"] for p in marks], float))
    return [dict(p, xy_px=[float(x), float(y)]) for p, (x, y) in zip(marks, P)]


def _register(img, neck):
    """register_lines, then (a refusal for the treble side alone) with the detected hand; (reg or
    None, reason, seconds of register_lines)."""
    from vpcalib.core.errors import InputError
    from vpcalib.photos.neck_detect import HAND_SIDE, register_lines

    t0 = time.perf_counter()
    try:
        return register_lines(img, neck), "", time.perf_counter() - t0
    except InputError as ex:
        dt = time.perf_counter() - t0
        if ex.reason != HAND_SIDE:
            return None, ex.message, dt
        first = ex.message
    from vpcalib.photos.detector import detect_fretting_hand

    det = detect_fretting_hand(img)
    if det is None:
        return None, first, dt
    t0 = time.perf_counter()
    try:
        return register_lines(img, neck, hand_px=det.landmarks.xy_px), "", dt + time.perf_counter() - t0
    except InputError as ex:
        return None, ex.message, dt + time.perf_counter() - t0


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
        timg, fn = transform(name, img)
        tm = _mapped(marks, fn)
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
    names = tuple(t for t in TRANSFORMS if not args.only or t in args.only.split(","))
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
