"""Benchmark: neck registration + locate, ms per photo, on the real folders (not a test).

For ``../shared/data/real/guitar-photos`` (marked frets and strings, annotated
fingertips), times per photo, the photo already read:

* ``register_points`` with the default model (auto: fitted-focal pinhole only where
  it fits as well as the free homography) and with ``model="homography"``;
* ``refine_with_strings`` (refit to the strings seen in the photo) on the result;
* ``locate_tips`` (press points, (string, fret), confidence) and the joint decode over
  the whole chord library (``decode_tips``) on the result;
* with **no marks**: ``register_lines`` (line detection, :mod:`vpcalib.photos.neck_detect`,
  at a working resolution of at most ``WORK_SIDE_PX``; ``--dots`` turns the inlay-dot
  numbering on, ``neck_detect.DOTS``)
  + locate, on both real folders (``hand-photos`` has no guitar necks: every photo
  should be refused), scored on ``guitar-photos`` against the marked frets (registered
  %, marks within a quarter fret spacing, photos wrong by more than a fret, strings
  right at the nut, even/odd-numbered photos, and the refusals counted by reason);

and prints ms/photo (median, mean), the registered count and the chord-set
agreement (with the decode; per-finger snap in brackets).
Usage::

    .venv/bin/python scripts/bench_neck.py [--repeat 3]
"""
from __future__ import annotations

import argparse
import re
import time
from collections import Counter
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--gap", action="store_true",
                    help="also the known-gap simulation: each numbering that passes, renumbered with its "
                         "nut (and wire 1) dropped, with and without the nut-contrast check")
    ap.add_argument("--dots", action="store_true",
                    help="number by the inlay dots where the nut cannot (neck_detect.DOTS, off by default)")
    ap.add_argument("--per-photo", action="store_true",
                    help="print each photo's line-detection outcome (registered, or the refusal)")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parent.parent.parent / "shared"))
    args = ap.parse_args()

    import cv2

    from vpcalib.core.chords import load_library
    from vpcalib.core.errors import InputError
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.measure import read_labels
    from vpcalib.measure.chord_decode import position_table
    from vpcalib.measure.locate import decode_tips, locate_tips, match_chord, position_tips
    from vpcalib.photos import neck_detect
    from vpcalib.photos.neck_csv import read_csv_folder
    from vpcalib.photos.neck_detect import register_lines
    from vpcalib.photos.neck_lines import refine_with_strings
    from vpcalib.photos.neck_pose import register_points

    neck_detect.DOTS = args.dots
    real = Path(args.shared) / "data" / "real"
    neck = NeckGeometry()
    lib = load_library(Path(args.shared) / "data" / "chords-db" / "guitar.json")
    g = real / "guitar-photos"
    doc = read_csv_folder(g)
    labels = read_labels(g, None)[0]
    table = position_table(lib, position_tips)
    images = {ph["image"]: cv2.imread(str(g / ph["image"]), cv2.IMREAD_GRAYSCALE) for ph in doc["photos"]}
    for model, refine in (("auto", True), ("auto", False), ("homography", True), ("homography", False)):
        ms_reg, ms_loc, n_ok, n_match, n_lab, n_snap = [], [], 0, 0, 0, 0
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
                snap = locate_tips(doc["_fingertips"][ph["image"]], reg, neck) if reg is not None else None
                loc = decode_tips(snap, neck, lib, table)[0] if reg is not None else None
                t2 = time.perf_counter()
                best_r, best_l = min(best_r, t1 - t0), min(best_l, t2 - t1)
            ms_reg.append(1e3 * best_r)
            if reg is None:
                continue
            n_ok += 1
            ms_loc.append(1e3 * best_l)
            pos = [p for p in lib if p.name == labels.get(ph["image"])]
            if pos:
                n_lab += 1
                n_match += match_chord(loc, pos) is not None
                n_snap += match_chord(snap, pos) is not None
        tot = np.array(ms_reg[:len(ms_loc)]) + np.array(ms_loc) if ms_loc else np.array([0.0])
        print(f"guitar-photos, marks, model {model}{'+strings' if refine else ''}: registered {n_ok}/{len(doc['photos'])}; "
              f"register {np.median(ms_reg):.1f} ms median ({np.mean(ms_reg):.1f} mean), "
              f"locate {np.median(ms_loc):.2f} ms median; register+locate {np.median(tot):.1f} ms median, "
              f"{tot.max():.1f} max; chord-set agreement {n_match}/{n_lab} = {100 * n_match / max(n_lab, 1):.0f} % "
              f"(snap {100 * n_snap / max(n_lab, 1):.0f} %)")
    # no marks: line detection (+ locate with the annotated fingertips); the treble side from the
    # skin beside the neck alone, then (as `vpcalib measure` does) from the detected hand's knuckles
    colour = {ph["image"]: cv2.imread(str(g / ph["image"])) for ph in doc["photos"]}
    from vpcalib.photos.detector import detect_fretting_hand

    hands = {k: (d.landmarks.xy_px if (d := detect_fretting_hand(img)) is not None else None)
             for k, img in colour.items()}
    for with_hand in (False, True):
        _lines_section(args, doc, labels, colour, hands if with_hand else {}, neck, lib, table)
    if args.gap:
        gap_simulation(colour, neck)
    h = real / "hand-photos"
    for sub in sorted(p for p in h.iterdir() if p.is_dir()):
        paths = sorted(sub.glob("*.jpg")) + sorted(sub.glob("*.png"))
        ms, n_ok = [], 0
        for path in paths:
            img = cv2.imread(str(path))
            t0 = time.perf_counter()
            try:
                register_lines(img, neck)
                n_ok += 1
            except InputError:
                pass
            ms.append(1e3 * (time.perf_counter() - t0))
        print(f"hand-photos/{sub.name}: {len(paths)} photos, no neck marks; line detection registered "
              f"{n_ok} (no guitar in these photos: 0 expected), {np.median(ms):.0f} ms median, "
              f"{np.max(ms):.0f} max")


def _lines_section(args, doc, labels, colour, hands, neck, lib, table) -> None:
    """The no-marks figures: line detection on every photo (``hands``: its landmarks where the
    treble side may come from the hand; empty: from the skin alone)."""
    from vpcalib.core.errors import InputError
    from vpcalib.measure.locate import decode_tips, locate_tips, match_chord
    from vpcalib.photos.neck_detect import register_lines_or_with_hand
    from vpcalib.photos.neck_score import reference_marks, score_registration

    ms, n_ok, good, tot_m, wrong, n_match, n_lab, n_prof, n_board = [], 0, 0, 0, 0, 0, 0, 0, 0
    reasons, parity, strings_ok, n_hand = Counter(), Counter(), 0, 0
    for ph in doc["photos"]:
        best = np.inf
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            try:
                # as `vpcalib measure`: the hand's knuckles where the side alone was refused
                reg = register_lines_or_with_hand(colour[ph["image"]], neck, hands.get(ph["image"]))
                loc = decode_tips(locate_tips(doc["_fingertips"][ph["image"]], reg, neck), neck, lib, table)[0]
            except InputError as ex:
                reg, why = None, ex.message
            best = min(best, time.perf_counter() - t0)
        ms.append(1e3 * best)
        par = "even" if int(re.findall(r"\d+", ph["image"])[0]) % 2 == 0 else "odd"
        parity[par, "n"] += 1
        if args.per_photo:
            print(f"    {ph['image']}: {'registered' if reg is not None else 'refused: ' + why}")
        if reg is None:
            reasons[re.sub(r"-?\d+(\.\d+)?", "#", why)[:80]] += 1
            continue
        n_ok += 1
        n_hand += reg.extra.get("side_from") == "hand"
        n_prof += bool(reg.extra["checks"].get("profile_wires"))
        n_board += bool(reg.extra["checks"].get("board_band"))
        parity[par, "ok"] += 1
        sc = score_registration(reg, reference_marks(ph["points"], neck, ph["image_size"]), neck)
        strings_ok += sc["strings_ok"]
        good += sc["frets_ok"]
        tot_m += sc["n_frets"]
        wrong += sc["off_by_fret"]
        pos = [p for p in lib if p.name == labels.get(ph["image"])]
        if pos:
            n_lab += 1
            n_match += match_chord(loc, pos) is not None
    side = "skin, else the hand's knuckles (as measure)" if hands else "skin only"
    print(f"guitar-photos, NO marks (line detection, treble side from {side}; {n_hand} by the hand) + locate: "
          f"registered {n_ok}/{len(doc['photos'])} "
          f"({100 * n_ok / len(doc['photos']):.0f} %); marks within 1/4 fret spacing {good}/{tot_m} "
          f"({100 * good / max(tot_m, 1):.0f} %); photos wrong by > 1 fret: {wrong}; "
          f"{np.median(ms):.0f} ms median, {np.max(ms):.0f} max; chord-set agreement {n_match}/{n_lab}; "
          f"strings right at the nut {strings_ok}/{n_ok}; even-numbered photos {parity['even', 'ok']}/"
          f"{parity['even', 'n']}, odd {parity['odd', 'ok']}/{parity['odd', 'n']}; {n_prof} of them with "
          f"profile wires, {n_board} on the board's edges from the wires")
    print("  refused, by reason:")
    for why, n in reasons.most_common():
        print(f"  {n:3d}  {why}")


def gap_simulation(colour: dict, neck) -> None:
    """The known gap on the real photos: every numbering that passes is tried again with its
    nut, and its nut and wire 1, dropped from the wires found (the nut and wire 1 out of view
    or hidden): any numbering that then passes is a fret or two low. Counted with the
    nut-contrast check (NUT_CONTRAST) and without it."""
    from vpcalib.core.errors import InputError
    from vpcalib.photos import neck_detect

    orig = neck_detect.number_wires
    tried, wrong = Counter(), Counter()

    def hook(u, sup, lines, bw, neck_, flip, e, shape, strength=None, **kw):
        res = orig(u, sup, lines, bw, neck_, flip, e, shape, strength, **kw)
        wu = [float(np.mean(res[0][n] @ e)) for n in sorted(res[0])]
        for n_drop in (1, 2):
            keep = [i for i in range(len(u)) if min(abs(float(np.mean(lines[i] @ e)) - x) for x in wu[:n_drop]) > 1]
            for st, key in ((None, "geometry only"), (strength, "with the nut contrast")):
                tried[key] += 1
                for fl in (False, True):
                    try:
                        orig(u[keep], sup[keep], lines[keep], bw, neck_, fl, e, shape, st)
                        wrong[key] += 1
                        break
                    except InputError:
                        pass
        return res

    neck_detect.number_wires = hook
    try:
        for img in colour.values():
            try:
                neck_detect.register_lines(img, neck)
            except InputError:
                pass
    finally:
        neck_detect.number_wires = orig
    for key in ("geometry only", "with the nut contrast"):
        print(f"known gap (nut, or nut and wire 1, dropped from the wires found), {key}: "
              f"{wrong[key]} of {tried[key]} renumbered (each a wrong read), the rest refused")


if __name__ == "__main__":
    main()
