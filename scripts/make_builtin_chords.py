"""Regenerate vpcalib/data/chords_builtin.json (the built-in chord library).

Open chords plus E- and A-shape barre chords, written in the open chord
database format (tombatossals/chords-db layout) so one reader serves both.
Run: python scripts/make_builtin_chords.py
"""
import json
from pathlib import Path

X = -1
# (key, suffix, frets relative to baseFret, fingers, baseFret, barres relative)
POSITIONS = [
    ("C", "major", [X, 3, 2, 0, 1, 0], [0, 3, 2, 0, 1, 0], 1, []),
    ("D", "major", [X, X, 0, 2, 3, 2], [0, 0, 0, 1, 3, 2], 1, []),
    ("E", "major", [0, 2, 2, 1, 0, 0], [0, 2, 3, 1, 0, 0], 1, []),
    ("G", "major", [3, 2, 0, 0, 0, 3], [2, 1, 0, 0, 0, 3], 1, []),
    ("A", "major", [X, 0, 2, 2, 2, 0], [0, 0, 1, 2, 3, 0], 1, []),
    ("A", "minor", [X, 0, 2, 2, 1, 0], [0, 0, 2, 3, 1, 0], 1, []),
    ("E", "minor", [0, 2, 2, 0, 0, 0], [0, 2, 3, 0, 0, 0], 1, []),
    ("D", "minor", [X, X, 0, 2, 3, 1], [0, 0, 0, 2, 3, 1], 1, []),
    ("E", "7", [0, 2, 0, 1, 0, 0], [0, 2, 0, 1, 0, 0], 1, []),
    ("A", "7", [X, 0, 2, 0, 2, 0], [0, 0, 2, 0, 3, 0], 1, []),
    ("D", "7", [X, X, 0, 2, 1, 2], [0, 0, 0, 2, 1, 3], 1, []),
    ("G", "7", [3, 2, 0, 0, 0, 1], [3, 2, 0, 0, 0, 1], 1, []),
    ("C", "7", [X, 3, 2, 3, 1, 0], [0, 3, 2, 4, 1, 0], 1, []),
    ("B", "7", [X, 2, 1, 2, 0, 2], [0, 2, 1, 3, 0, 4], 1, []),
    ("C", "maj7", [X, 3, 2, 0, 0, 0], [0, 3, 2, 0, 0, 0], 1, []),
    ("F", "maj7", [X, X, 3, 2, 1, 0], [0, 0, 3, 2, 1, 0], 1, []),
    ("D", "maj7", [X, X, 0, 2, 2, 2], [0, 0, 0, 1, 2, 3], 1, []),
    ("A", "maj7", [X, 0, 2, 1, 2, 0], [0, 0, 2, 1, 3, 0], 1, []),
    ("A", "m7", [X, 0, 2, 0, 1, 0], [0, 0, 2, 0, 1, 0], 1, []),
    ("E", "m7", [0, 2, 0, 0, 0, 0], [0, 2, 0, 0, 0, 0], 1, []),
    ("D", "m7", [X, X, 0, 2, 1, 1], [0, 0, 0, 2, 1, 1], 1, [1]),
    ("A", "sus2", [X, 0, 2, 2, 0, 0], [0, 0, 1, 2, 0, 0], 1, []),
    ("A", "sus4", [X, 0, 2, 2, 3, 0], [0, 0, 1, 2, 3, 0], 1, []),
    ("D", "sus2", [X, X, 0, 2, 3, 0], [0, 0, 0, 1, 3, 0], 1, []),
    ("D", "sus4", [X, X, 0, 2, 3, 3], [0, 0, 0, 1, 3, 4], 1, []),
    ("E", "sus4", [0, 2, 2, 2, 0, 0], [0, 2, 3, 4, 0, 0], 1, []),
    ("C", "add9", [X, 3, 2, 0, 3, 0], [0, 2, 1, 0, 3, 0], 1, []),
]
E_SHAPE = ([1, 3, 3, 2, 1, 1], [1, 3, 4, 2, 1, 1])
EM_SHAPE = ([1, 3, 3, 1, 1, 1], [1, 3, 4, 1, 1, 1])
E7_SHAPE = ([1, 3, 1, 2, 1, 1], [1, 3, 1, 2, 1, 1])
A_SHAPE = ([X, 1, 3, 3, 3, 1], [0, 1, 2, 3, 4, 1])
AM_SHAPE = ([X, 1, 3, 3, 2, 1], [0, 1, 3, 4, 2, 1])
A7_SHAPE = ([X, 1, 3, 1, 3, 1], [0, 1, 3, 1, 4, 1])
for key, base in [("F", 1), ("F#", 2), ("G", 3), ("Ab", 4), ("A", 5), ("Bb", 6), ("B", 7)]:
    POSITIONS.append((key, "major", *E_SHAPE, base, [1]))
for key, base in [("F", 1), ("F#", 2), ("G", 3), ("A", 5)]:
    POSITIONS.append((key, "minor", *EM_SHAPE, base, [1]))
for key, base in [("F", 1), ("G", 3)]:
    POSITIONS.append((key, "7", *E7_SHAPE, base, [1]))
for key, base in [("Bb", 1), ("B", 2), ("C", 3), ("D", 5)]:
    POSITIONS.append((key, "major", *A_SHAPE, base, [1]))
for key, base in [("Bb", 1), ("B", 2), ("C", 3), ("C#", 4)]:
    POSITIONS.append((key, "minor", *AM_SHAPE, base, [1]))
POSITIONS.append(("B", "7", *A7_SHAPE, 2, [1]))

KEYS = ["C", "C#", "D", "Eb", "E", "F", "F#", "G", "Ab", "A", "Bb", "B"]


def build() -> dict:
    chords: dict = {}
    for key, suffix, frets, fingers, base, barres in POSITIONS:
        group = chords.setdefault(key, [])
        entry = next((c for c in group if c["suffix"] == suffix), None)
        if entry is None:
            entry = {"key": key, "suffix": suffix, "positions": []}
            group.append(entry)
        pos = {"frets": frets, "fingers": fingers, "baseFret": base, "barres": barres}
        if barres and min(f for f in frets if f >= 0) == 1 and frets.count(1) >= 3:
            pos["capo"] = True
        entry["positions"].append(pos)
    ordered = {k: chords[k] for k in KEYS if k in chords}
    n = sum(len(c["positions"]) for g in ordered.values() for c in g)
    return {"main": {"strings": 6, "fretsOnChord": 4, "name": "vpcalib-builtin", "numberOfChords": n},
            "tunings": {"standard": ["E2", "A2", "D3", "G3", "B3", "E4"]},
            "keys": [k for k in KEYS if k in ordered],
            "suffixes": sorted({p[1] for p in POSITIONS}),
            "chords": ordered}


if __name__ == "__main__":
    out = Path(__file__).resolve().parent.parent / "vpcalib" / "data" / "chords_builtin.json"
    doc = build()
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out} ({doc['main']['numberOfChords']} positions)")
