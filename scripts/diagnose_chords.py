"""Why does a located chord not match its label? Per photo of
../shared/data/real/guitar-photos: the predicted (string, fret) per finger, the
nearest chords-db position of the labelled chord, and what differs.

    python scripts/diagnose_chords.py [--folder DIR] [--chords FILE]

Each photo's pressed set is decoded jointly over the whole library
(:mod:`vpcalib.measure.chord_decode`); ``--no-decode`` shows the independent
per-finger snap; ``--press fitted`` takes the press points from the fitted hand
(:mod:`vpcalib.measure.fitted_press`) instead of the pad model. Prints one line per photo and a tally of the kinds of difference (string off
towards 6 / towards 1, fret off, finger pressing that the position leaves free,
barre, ...), then per finger of the nearest labelled position: how often its string and fret
are right and its signed offset across the strings (string spacings, + = towards the 6th),
per half (even / odd photos); with ``--press fitted`` also on the photos that use the fitted
hand, for both press points.
"""
from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np

from vpcalib.core.chords import load_library
from vpcalib.core.neck import NeckGeometry
from vpcalib.measure.locate import locate_folder, position_tips

ROOT = Path(__file__).resolve().parent.parent


def diff(seen: dict, want: dict) -> list:
    """Kinds of difference between located {finger: (string, fret)} and a position's tips."""
    out = []
    for f, (s, n) in seen.items():
        if f not in want:
            out.append(f"f{f}:not-in-position")
            continue
        ws, wn = want[f]
        if s != ws:
            out.append(f"f{f}:string{'+' if s > ws else '-'}{abs(s - ws)}")   # + = towards string 6
        if n != wn:
            out.append(f"f{f}:fret{'+' if n > wn else '-'}{abs(n - wn)}")
    return out


def finger_errors(doc: dict, lib: list, neck, names=None) -> dict:
    """Per half ("even" / "odd" photo numbers): (n fingers, string right, fret right, median signed
    and median absolute offset across the strings in spacings, + = towards the 6th string), over the
    fingers of the labelled chord's position nearest the located tips (``names``: only those photos)."""
    rows = {"even": [], "odd": []}
    for p in doc["photos"]:
        if p["status"] != "ok" or "chord" not in p or (names is not None and p["image"] not in names):
            continue
        pos = [q for q in lib if q.name == p["chord"]]
        tips = {k + 1: t for k, t in enumerate(p["fingertips"]) if t["visible"]}
        if not pos or not p["image"][5:-4].isdigit():
            continue

        def err(q):
            return sum(abs(tips[f]["string"] - s) + abs(tips[f]["fret"] - n)
                       for f, (s, n) in position_tips(q).items() if f in tips)

        for f, (s, n) in position_tips(min(pos, key=err)).items():
            if f in tips:
                x = float(neck.press_x(n))
                spacing = float(neck.string_y(5, x) - neck.string_y(0, x)) / 5
                off = -(tips[f]["y_mm"] - float(neck.string_y(6 - s, x))) / spacing
                rows["odd" if int(p["image"][5:-4]) % 2 else "even"].append(
                    (tips[f]["string"] == s, tips[f]["fret"] == n, off))
    out = {}
    for half, r in rows.items():
        r = np.array(r, float).reshape(-1, 3)
        out[half] = (len(r), *(np.round([r[:, 0].mean(), r[:, 1].mean(), np.median(r[:, 2]),
                                         np.median(np.abs(r[:, 2]))], 2).tolist() if len(r) else []))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--folder", default=str(ROOT / ".." / "shared" / "data" / "real" / "guitar-photos"))
    ap.add_argument("--chords", default=str(ROOT / ".." / "shared" / "data" / "chords-db" / "guitar.json"))
    ap.add_argument("--no-decode", action="store_true")
    ap.add_argument("--press", choices=("pad", "fitted"), default="pad",
                    help="press point: the pad model on the tip landmarks, or the fitted hand's pads")
    a = ap.parse_args()
    doc = locate_folder(a.folder, chords=a.chords, decode=not a.no_decode, press=a.press)
    lib = load_library(a.chords)
    neck = NeckGeometry.from_json(doc["neck"])
    tally = collections.Counter()
    half = {0: [0, 0], 1: [0, 0]}
    for p in doc["photos"]:
        if p["status"] != "ok" or "chord" not in p:
            continue
        seen = {k + 1: (t["string"], t["fret"]) for k, t in enumerate(p["fingertips"])
                if t["visible"] and t.get("pressing", True)}
        pos = [q for q in lib if q.name == p["chord"]]
        best = min(pos, key=lambda q: len(diff(seen, position_tips(q))))
        d = diff(seen, position_tips(best))
        conf = " ".join(f"{t['confidence']:.2f}" for t in p["fingertips"] if t["visible"])
        mark = "OK " if p.get("chord_match") else "BAD"
        bar = "barre" if best.barres else ""
        dec = p.get("decode", {})
        print(f"{mark} {p['image']:12s} dec {dec.get('id')} {dec.get('share', 0):.2f} {dec.get('loss_nats')} {p['chord']:3s} seen {seen} best {best.id} {position_tips(best)} "
              f"{bar} diff {d} conf {conf}")
        h = int(p["image"][5:-4]) % 2 if p["image"][5:-4].isdigit() else 0
        half[h][0] += bool(p.get("chord_match"))
        half[h][1] += 1
        if not p.get("chord_match"):
            tally.update(x.split(":")[1] for x in d)
            tally["barre_photos" if best.barres else "open_photos"] += 1
    print(doc["summary"])
    if a.press == "fitted":
        hf = [p.get("hand_fit", {}) for p in doc["photos"]]
        print("hand fitted on %d of %d photos; fallbacks: %s" % (
            sum(h.get("status") == "ok" for h in hf), len(hf),
            dict(collections.Counter(h["message"].split(" lie ")[0] for h in hf if h.get("status") == "failed"))))
    print(dict(tally))
    print("chord-set agreement: even photos %d/%d, odd photos %d/%d" % (*half[0], *half[1]))
    what = "(n fingers, string right, fret right, median / median |offset| across strings, spacings)"
    print("per finger", what, finger_errors(doc, lib, neck))
    if a.press == "fitted":
        used = {p["image"] for p in doc["photos"] if p.get("hand_fit", {}).get("status") == "ok"}
        pad = locate_folder(a.folder, chords=a.chords, decode=not a.no_decode, press="pad")
        print("on the %d photos with the fitted hand: fitted" % len(used), finger_errors(doc, lib, neck, used),
              "pad model", finger_errors(pad, lib, neck, used))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
