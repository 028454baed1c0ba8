"""Chord libraries in the open chord-database format, and fingertip targets.

A library file has the layout of the widely used open chord databases
(e.g. tombatossals/chords-db ``lib/guitar.json``)::

    {"main": {...}, "chords": {"C": [{"key": "C", "suffix": "major",
      "positions": [{"frets": [-1, 3, 2, 0, 1, 0], "fingers": [0, 3, 2, 0, 1, 0],
                     "baseFret": 1, "barres": [], "capo": false, "midi": [...]}]}]}}

``frets`` and ``fingers`` run from the 6th string to the 1st; frets are -1
(muted), 0 (open) or relative to ``baseFret`` (absolute = fret + baseFret - 1);
``fingers`` are 0 (none) or 1..4 (index..little; -1, which published files
use on a few muted strings, reads as none); ``barres`` are relative frets.

:func:`analyse` checks that a position is physically sensible and turns it
into :class:`ChordTargets` for the energy; a position that is not sensible gets
a reason instead of a silent solve.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.neck import N_STRINGS, NeckGeometry

BUILTIN_PATH = Path(__file__).resolve().parent.parent / "data" / "chords_builtin.json"
SUFFIX_NAMES = {"major": "", "minor": "m"}
#: Largest fret span (highest minus lowest pressed fret) a position may have.
MAX_FRET_SPAN = 4


@dataclass(frozen=True)
class ChordPosition:
    """One position of a chord, frets made absolute.

    Attributes
    ----------
    name : str
        Chord name, key + suffix (``"C"``, ``"Am"``, ``"G7"``, ``"C/E"``).
    index : int
        Which position of that chord (0 = first listed).
    frets : tuple of 6 int
        Absolute frets, 6th string first; -1 muted, 0 open.
    fingers : tuple of 6 int
        0 none, 1..4 index..little.
    barres : tuple of int
        Absolute barre frets.
    base_fret : int
    capo : bool
    field : str
        JSON path of the position in its file, for messages.
    """

    name: str
    index: int
    frets: tuple
    fingers: tuple
    barres: tuple = ()
    base_fret: int = 1
    capo: bool = False
    field: str = ""

    @property
    def id(self) -> str:
        """Unique id in a library: the name, with ``@k`` for positions k > 0."""
        return self.name if self.index == 0 else f"{self.name}@{self.index}"


def chord_name(key: str, suffix: str) -> str:
    """``"C" + "minor"`` -> ``"Cm"``; other suffixes are appended as written."""
    return key + SUFFIX_NAMES.get(suffix, suffix)


def load_library(source: str | os.PathLike = "builtin") -> list[ChordPosition]:
    """Read a chord library file (``"builtin"`` for the built-in one).

    Raises
    ------
    InputError
        If the file is missing, not JSON, or does not match
        ``data_schema/chord_library.schema.json`` (a negative fret other
        than -1 is such a mismatch).
    """
    path = BUILTIN_PATH if str(source) == "builtin" else Path(source)
    doc = read_json(path, "chord_library")
    out: list[ChordPosition] = []
    for key, chords in doc["chords"].items():
        for ci, chord in enumerate(chords):
            name = chord_name(chord.get("key", key), chord["suffix"])
            for pi, pos in enumerate(chord["positions"]):
                base = int(pos.get("baseFret", 1))
                frets = tuple(f if f <= 0 else f + base - 1 for f in pos["frets"])
                barres = tuple(b + base - 1 for b in pos.get("barres", []))
                out.append(ChordPosition(
                    name=name, index=pi, frets=frets, fingers=tuple(max(f, 0) for f in pos["fingers"]),
                    barres=barres, base_fret=base, capo=bool(pos.get("capo", False)),
                    field=f"$.chords.{key}[{ci}].positions[{pi}]"))
    seen: dict = {}
    for p in out:
        if p.id in seen:
            # one id would silently stand for two shapes (select, tables, plans look ids up)
            raise InputError(f"chord id {p.id!r} is given twice ({seen[p.id]} and {p.field})", path=str(path),
                             field=p.field, fix="list each key/suffix once, its shapes as its positions")
        seen[p.id] = p.field
    return out


def select(library: list[ChordPosition], names, *, path: str = "") -> list[ChordPosition]:
    """The positions with the given ids (``"C"``, ``"F@1"``), in that order.

    Raises InputError naming the first unknown id.
    """
    by_id = {p.id: p for p in library}
    out = []
    for n in names:
        if n not in by_id:
            close = [k for k in by_id if k.lower().startswith(n.lower()[:1])][:8]
            raise InputError(f"unknown chord {n!r}", path=path or None, field="chord",
                             fix=f"use one of the library's ids, e.g. {', '.join(close) or 'C, G, Am'}")
        out.append(by_id[n])
    return out


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ChordTargets:
    """What the energy needs of a chord position (a pytree of arrays).

    Shapes are given for one chord; a batch adds a leading axis.

    Attributes
    ----------
    tip_mm : (5, 3) array
        Target P_i of each fingertip in the neck frame, mm (0 where unused).
    press : (5,) array
        1.0 for a finger whose tip presses a string (eta_i applies), else 0.
    barre : (5,) array
        1.0 for a finger that barres (its PIP and DIP lie on the fret line).
    barre_x_mm : (5,) array
        x of that fret line, mm.
    anchor_x_mm : () array
        Where along the neck the chord sits (mean x of its pressed points);
        the palm-placement prior is centred relative to it.
    """

    tip_mm: jax.Array
    press: jax.Array
    barre: jax.Array
    barre_x_mm: jax.Array
    anchor_x_mm: jax.Array


@dataclass(frozen=True)
class Analysis:
    """Result of :func:`analyse`: targets, or why there are none."""

    position: ChordPosition
    targets: ChordTargets | None
    status: str  # "ok" or "invalid"
    message: str = ""
    pressed: tuple = ()  # per finger 1..4: (string index, fret) of the tip, or None


def analyse(pos: ChordPosition, neck: NeckGeometry) -> Analysis:
    """Check a position and build its fingertip targets.

    Invalid (with a message) when a finger is on an open or muted string, a
    fretted string has no finger and no barre covers it, one finger is on two
    frets, a barre has no finger, or the pressed frets span more than
    :data:`MAX_FRET_SPAN` frets.
    """
    def bad(msg):
        return Analysis(pos, None, "invalid", msg)

    frets, fingers = pos.frets, pos.fingers
    string_label = lambda s: f"string {N_STRINGS - s}"  # noqa: E731 - 6th..1st
    for s in range(N_STRINGS):
        if fingers[s] > 0 and frets[s] <= 0:
            what = "muted" if frets[s] < 0 else "open"
            return bad(f"finger {fingers[s]} is on {what} {string_label(s)}")
    strings_of = {f: [s for s in range(N_STRINGS) if fingers[s] == f] for f in range(1, 5)}
    fret_of = {}
    for f, ss in strings_of.items():
        fs = sorted({frets[s] for s in ss})
        if len(fs) > 1:
            return bad(f"finger {f} is on two frets ({', '.join(map(str, fs))}) without a barre")
        if fs:
            fret_of[f] = fs[0]
    barre_fingers = {}
    for b in pos.barres:
        cands = [f for f, ss in strings_of.items() if ss and fret_of.get(f) == b]
        if not cands:
            return bad(f"barre at fret {b} has no finger on that fret")
        f = max(cands, key=lambda f: len(strings_of[f]))
        barre_fingers[f] = b
    # A finger on several strings of one fret is a (partial) barre even when
    # the file lists none: that is how a single finger plays them.
    for f, ss in strings_of.items():
        if len(ss) > 1:
            barre_fingers.setdefault(f, fret_of[f])
    for s in range(N_STRINGS):
        if frets[s] > 0 and fingers[s] == 0:
            covered = any(b == frets[s] and min(strings_of[f]) <= s for f, b in barre_fingers.items())
            if not covered:
                return bad(f"fretted {string_label(s)} (fret {frets[s]}) has no finger")
    pressed_frets = [fr for fr in frets if fr > 0]
    if pressed_frets and max(pressed_frets) - min(pressed_frets) > MAX_FRET_SPAN:
        return bad(f"frets {min(pressed_frets)} to {max(pressed_frets)}: a span of "
                   f"{max(pressed_frets) - min(pressed_frets)} frets, more than a hand reaches "
                   f"({MAX_FRET_SPAN})")
    if pressed_frets and max(pressed_frets) > neck.n_frets:
        return bad(f"fret {max(pressed_frets)} is beyond the neck's {neck.n_frets} frets")

    tip = np.zeros((5, 3))
    press = np.zeros(5)
    barre = np.zeros(5)
    barre_x = np.zeros(5)
    pressed = [None] * 5
    xs = []
    for f, ss in strings_of.items():
        if not ss:
            continue
        # The tip presses the string furthest across the neck (lowest index):
        # the hand comes from the treble side, and a barre lies over the rest.
        s = min(ss)
        tip[f] = neck.target(s, fret_of[f])
        press[f] = 1.0
        pressed[f] = (s, fret_of[f])
        xs.append(tip[f, 0])
        if f in barre_fingers:
            barre[f] = 1.0
            barre_x[f] = neck.press_x(barre_fingers[f])
    anchor = float(np.mean(xs)) if xs else float(neck.press_x(2))
    targets = ChordTargets(tip_mm=host_array(tip), press=host_array(press),
                           barre=host_array(barre), barre_x_mm=host_array(barre_x),
                           anchor_x_mm=host_array(anchor))
    return Analysis(pos, targets, "ok", "", tuple(pressed))


def random_positions(n: int, seed: int = 0) -> list[ChordPosition]:
    """Random playable-looking positions, for tests and benchmarks.

    Each has 1-4 pressing fingers on distinct strings, frets within two of a
    base fret in 1..9, fingers in fret order (index lowest); unfretted
    strings open or muted at random. Deterministic for ``seed``.
    """
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        base = int(rng.integers(1, 10))
        fingers = sorted(rng.choice([1, 2, 3, 4], size=int(rng.integers(1, 5)), replace=False))
        strings = rng.choice(N_STRINGS, size=len(fingers), replace=False)
        frets = sorted(int(base + rng.integers(0, 3)) for _ in fingers)
        fr, fg = [-1] * N_STRINGS, [0] * N_STRINGS
        for f, s, k in zip(fingers, strings, frets):
            fr[s], fg[s] = k, int(f)
        for s in range(N_STRINGS):
            if fr[s] < 0 and rng.uniform() < 0.6:
                fr[s] = 0
        out.append(ChordPosition(name=f"random{len(out)}", index=0, frets=tuple(fr), fingers=tuple(fg)))
    return out


def stack_targets(targets: list[ChordTargets]) -> ChordTargets:
    """Stack chords into one batch (leading axis = chord)."""
    def stack(*xs):
        # host data is stacked on the host: jnp.stack compiles a program per shape
        if any(isinstance(x, jax.core.Tracer) for x in xs):
            return jnp.stack(xs)
        return host_array(np.stack([np.asarray(x) for x in xs]))

    return jax.tree_util.tree_map(stack, *targets)
