"""MIDI in: held notes -> a chord of the pose table.

The recogniser keeps the set of held notes (note_on with velocity > 0 adds,
note_off or velocity 0 removes). After each note_on, once at least
:data:`MIN_NOTES` distinct pitch classes are held, the set of pitch classes
is compared with every table position's (its frets on a guitar in standard
tuning, :data:`STANDARD_TUNING_MIDI`), or with a note-to-chord map file
(``{"format": "vpcalib.midi_map", "version": 1, "chords": {"C": [48, 52, 55]}}``,
compared as pitch classes too). Equal sets match; several positions of one
chord match alike and the one without ``@k`` (else the first) wins. A held
set that matches nothing is reported (the caller logs it) and the hand
stays where it is.

Ports: :func:`open_input` opens a virtual rtmidi input port (needs the ALSA
sequencer, ``/dev/snd/seq``, on Linux) and calls back per message;
:class:`LoopbackPort` is an in-memory port with the same callback, for
machines without a sequencer and for tests.
"""
from __future__ import annotations

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json

#: Open strings, 6th to 1st: E2 A2 D3 G3 B3 E4.
STANDARD_TUNING_MIDI = (40, 45, 50, 55, 59, 64)
#: Fewer distinct pitch classes than this are not yet a chord (notes still arriving).
MIN_NOTES = 3


def position_pitch_classes(frets) -> frozenset:
    """Pitch classes (0 = C) sounded by a position's frets (6th string first, -1 muted)."""
    return frozenset((STANDARD_TUNING_MIDI[s] + f) % 12 for s, f in enumerate(frets) if f >= 0)


def table_chord_sets(table: dict) -> dict:
    """{frozenset of pitch classes: position id} of the table's positions with a pose."""
    out: dict = {}
    for e in table.get("positions", []):
        if e.get("status") == "invalid" or "a" not in e or "frets" not in e:
            continue
        key = position_pitch_classes(e["frets"])
        prev = out.get(key)
        if prev is None or ("@" in prev and "@" not in e["id"]):
            out[key] = e["id"]
    return out


def load_midi_map(path) -> dict:
    """{frozenset of pitch classes: chord id} from a map file (module doc)."""
    doc = read_json(path, "midi_map")
    out = {}
    for chord, notes in doc["chords"].items():
        key = frozenset(int(n) % 12 for n in notes)
        if key in out:
            raise InputError(f"chords {out[key]!r} and {chord!r} have the same notes", path=str(path),
                             field=f"$.chords.{chord}", fix="give each chord its own pitch classes")
        out[key] = chord
    return out


class ChordRecognizer:
    """Held notes -> chord events.

    Parameters
    ----------
    chord_sets : dict
        {frozenset of pitch classes: chord id} (:func:`table_chord_sets` or :func:`load_midi_map`).
    """

    def __init__(self, chord_sets: dict):
        self.chord_sets = dict(chord_sets)
        self.held: set = set()
        self.current: str | None = None

    def feed(self, msg) -> tuple:
        """One mido message -> (chord id or None, problem text or None).

        A chord id is returned only when the recognised chord changes.
        """
        kind = getattr(msg, "type", None)
        if kind == "note_on" and msg.velocity > 0:
            self.held.add(int(msg.note))
        elif kind in ("note_off", "note_on"):
            self.held.discard(int(msg.note))
            return None, None
        else:
            return None, None
        pcs = frozenset(n % 12 for n in self.held)
        if len(pcs) < MIN_NOTES:
            return None, None
        chord = self.chord_sets.get(pcs)
        if chord is None:
            names = "C C# D D# E F F# G G# A A# B".split()
            return None, (f"held notes {sorted(self.held)} (pitch classes {' '.join(names[p] for p in sorted(pcs))}) "
                          "match no chord of the table")
        if chord == self.current:
            return None, None
        self.current = chord
        return chord, None


class LoopbackPort:
    """An in-memory MIDI port: :meth:`send` hands each message to the callback (mido's port interface)."""

    def __init__(self, name: str = "vpcalib loopback", callback=None):
        self.name = name
        self.callback = callback
        self.closed = False

    def send(self, msg) -> None:
        if not self.closed and self.callback is not None:
            self.callback(msg)

    def close(self) -> None:
        self.closed = True


def open_input(name: str, callback):
    """A virtual rtmidi input port called ``name`` calling ``callback(msg)``; raises OSError if impossible."""
    import mido

    try:
        return mido.open_input(name, virtual=True, callback=callback)
    except Exception as e:  # rtmidi raises its own error types (no ALSA sequencer, ...)
        raise OSError(f"cannot open a virtual MIDI input {name!r}: {e}") from e


__all__ = ["STANDARD_TUNING_MIDI", "MIN_NOTES", "position_pitch_classes", "table_chord_sets", "load_midi_map",
           "ChordRecognizer", "LoopbackPort", "open_input"]
