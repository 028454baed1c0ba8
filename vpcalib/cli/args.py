"""Declared command-line values, checked before any work starts.

A command declares each input, output and number with one of these argparse
``type=`` functions; argparse calls them while parsing, so a bad value is
refused before anything is read, computed or written (docs/cli.md)::

    p.add_argument("--fps", type=finite_float(1, 240), default=30.0)
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--table", type=input_file(), required=True)
    p.add_argument("--chords", type=input_file(presets=("builtin",)), default="builtin")
    p.add_argument("--out", type=output_file(), default="table.json")
    p.add_argument("--png-dir", type=output_dir(), default=None)

Each returns the text unchanged (paths stay ``str``) or the number, and
raises :class:`argparse.ArgumentTypeError`, which the parser of
:mod:`vpcalib.cli.main` turns into one line and exit status 2. Nothing here
creates, opens for writing or modifies a file.
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Callable

from vpcalib.core.errors import InputError

#: Exit statuses of every command (README, docs/cli.md): success, the machine's
#: limit (vpcalib.core.jit_memory), bad input, partial (some photos failed;
#: the output says which), interrupted.
EXIT_OK, EXIT_LIMIT, EXIT_BAD_INPUT, EXIT_PARTIAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

#: The largest seed numpy's generators take from one 32-bit word.
MAX_SEED = 2 ** 32 - 1


def _fail(message: str, fix: str | None = None):
    raise argparse.ArgumentTypeError(message + (f" (fix: {fix})" if fix else ""))


def _bounds_text(lo, hi, lo_open, hi_open) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return " and ".join(parts)


class _Number:
    """An argparse type for a finite number in a range (see :func:`finite_float`)."""

    numeric = True

    def __init__(self, kind, lo, hi, lo_open, hi_open, unit):
        self.kind, self.lo, self.hi = kind, lo, hi
        self.lo_open, self.hi_open, self.unit = lo_open, hi_open, unit
        self.__name__ = "whole number" if kind is int else "number"

    def __repr__(self):
        return f"{self.__name__} {_bounds_text(self.lo, self.hi, self.lo_open, self.hi_open)}"

    def __call__(self, text: str):
        want = _bounds_text(self.lo, self.hi, self.lo_open, self.hi_open) + (f" {self.unit}" if self.unit else "")
        try:
            # ASCII only: Python would also read '١' (Arabic-Indic one) or ' 1_0 ' as numbers
            if not str(text).isascii() or "_" in str(text):
                raise ValueError
            v = self.kind(str(text).strip())
        except (ValueError, OverflowError):
            _fail(f"{text!r} is not a {self.__name__}", f"give a {self.__name__} {want}")
        if self.kind is float and not math.isfinite(v):
            _fail(f"{text!r} is not a finite number", f"give a number {want}")
        lo, hi = self.lo, self.hi
        if lo is not None and (v < lo or (self.lo_open and v == lo)):
            _fail(f"{text} is out of range", f"give a {self.__name__} {want}")
        if hi is not None and (v > hi or (self.hi_open and v == hi)):
            _fail(f"{text} is out of range", f"give a {self.__name__} {want}")
        return v


def finite_float(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 hi_open: bool = False, unit: str = "") -> Callable[[str], float]:
    """A finite float in ``[lo, hi]`` (``lo_open``/``hi_open``: exclude the end).

    NaN, ±inf and overflowing literals (``1e999``) are refused, so a value
    can never slip past a ``> 0`` check further down.
    """
    return _Number(float, lo, hi, lo_open, hi_open, unit)


def int_range(lo: int | None = None, hi: int | None = None, *, unit: str = "") -> Callable[[str], int]:
    """A whole number in ``[lo, hi]`` (sizes, counts, steps: ``hi`` keeps allocations finite)."""
    return _Number(int, lo, hi, False, False, unit)


#: Hand lengths (wrist crease to middle fingertip) a command accepts, mm: far
#: beyond children's and adults' hands on either side, so that a typo (1e9,
#: 18.5 for 185) is refused instead of giving fingertip errors of 1e8 mm.
HAND_MIN_MM, HAND_MAX_MM = 100.0, 300.0

#: Seeds: whole numbers 0 .. 2³²−1 (numpy refuses negative seeds).
SEED = int_range(0, MAX_SEED)


def _readable(p: Path) -> None:
    if not os.access(p, os.R_OK):
        _fail(f"{p}: cannot be read (permission denied)", "check the file's permissions")


class InputArg(str):
    """A path the command reads (the value of an ``input_*`` option): :func:`clobbered` checks
    that no output of the same command is written over it."""


class OutputArg(str):
    """A file the command writes (the value of an :func:`output_file` option; output folders are
    merged into, not written over, and are not checked)."""


def clobbered(args) -> str:
    """Why the parsed ``args`` would write an output over one of their inputs or over another
    output (``--out`` given the input's own path: the input is lost, and the command said
    "wrote"), or ""."""
    def paths(kind):
        for name, v in sorted(vars(args).items()):
            for x in (v if isinstance(v, (list, tuple)) else [v]):
                if isinstance(x, kind):
                    yield name, Path(x).resolve()

    def same(a: Path, b: Path) -> bool:
        # resolved paths, and the file itself where both exist (a hard link, a case-insensitive disk)
        if a == b:
            return True
        try:
            return a.exists() and b.exists() and os.path.samefile(a, b)
        except OSError:
            return False

    outs = list(paths(OutputArg))
    ins = list(paths(InputArg))
    for k, (name, out) in enumerate(outs):
        opt = f"--{name.replace('_', '-')}"
        if any(same(out, inp) for _, inp in ins):
            return f"{opt} {out} is also an input of this command: writing it would destroy that input"
        for oname, other in outs[k + 1:]:
            if same(out, other):
                return (f"{opt} and --{oname.replace('_', '-')} are the same file ({out}): one output "
                        "would be lost")
    return ""


def input_file(presets: tuple = ()) -> Callable[[str], str]:
    """An existing, readable file, or one of the named ``presets`` (e.g. ``"builtin"``)."""

    def check(text: str) -> str:
        if text in presets:
            return text
        p = Path(text)
        if not p.exists():
            _fail(f"{p}: file not found", "check the path" + (f", or use {' / '.join(map(repr, presets))}"
                                                                if presets else ""))
        if p.is_dir():
            _fail(f"{p}: is a folder, not a file", "give the file itself")
        _readable(p)
        return InputArg(text)

    check.__name__ = "input file"
    return check


def input_dir() -> Callable[[str], str]:
    """An existing, readable folder."""

    def check(text: str) -> str:
        p = Path(text)
        if not p.exists():
            _fail(f"{p}: folder not found", "check the path")
        if not p.is_dir():
            _fail(f"{p}: is a file, not a folder", "give the folder that holds the files")
        if not os.access(p, os.R_OK | os.X_OK):
            _fail(f"{p}: cannot be read (permission denied)", "check the folder's permissions")
        return InputArg(text)

    check.__name__ = "input folder"
    return check


def input_path() -> Callable[[str], str]:
    """An existing, readable file or folder (e.g. one photo or a folder of photos)."""

    def check(text: str) -> str:
        p = Path(text)
        if not p.exists():
            _fail(f"{p}: not found", "check the path")
        _readable(p)
        return InputArg(text)

    check.__name__ = "input path"
    return check


def _writable_place(p: Path) -> None:
    # The nearest existing ancestor must be a writable folder: the output (and
    # any folders above it) can then be created there at the end of the work.
    a = p.parent
    while not a.exists() and a != a.parent:
        a = a.parent
    if not a.is_dir():
        _fail(f"{p}: {a} is a file, not a folder", "choose an output path inside a folder")
    if not os.access(a, os.W_OK | os.X_OK):
        _fail(f"{p}: cannot write in {a} (permission denied)", "choose a writable place")


def output_file(suffixes: tuple = ()) -> Callable[[str], str]:
    """A file that can be written: not a folder, in a writable place; ``suffixes`` if given."""

    def check(text: str) -> str:
        p = Path(text)
        if suffixes and p.suffix.lower() not in suffixes:
            _fail(f"{p}: expected a {' or '.join(suffixes)} file", f"name it *{suffixes[0]}")
        if p.is_dir():
            _fail(f"{p}: is a folder", "give a file name for the output")
        if p.exists() and not os.access(p, os.W_OK):
            _fail(f"{p}: cannot be replaced (permission denied)", "choose another output file")
        _writable_place(p)
        return OutputArg(text)

    check.__name__ = "output file"
    return check


def output_dir() -> Callable[[str], str]:
    """A folder that can be written (existing, or creatable in a writable place)."""

    def check(text: str) -> str:
        p = Path(text)
        if p.exists() and not p.is_dir():
            _fail(f"{p}: is a file, not a folder", "give a folder for the outputs")
        if p.exists() and not os.access(p, os.W_OK | os.X_OK):
            _fail(f"{p}: cannot write in it (permission denied)", "choose a writable folder")
        _writable_place(p)
        return text

    check.__name__ = "output folder"
    return check


def checked(fn: Callable[[str], object], name: str = "value") -> Callable[[str], object]:
    """An argparse type from a library parser that raises InputError (e.g. a board spec)."""

    def check(text: str):
        try:
            return fn(text)
        except InputError as e:
            # the option is named by argparse; the error's own field would repeat it
            inner = InputError(e.message, path=e.path, fix=e.fix) if e.field and e.field.startswith("--") else e
            raise argparse.ArgumentTypeError(inner.one_line()) from None

    check.__name__ = name
    return check


__all__ = ["InputArg", "OutputArg", "clobbered", "EXIT_OK", "EXIT_LIMIT", "EXIT_BAD_INPUT", "EXIT_PARTIAL", "EXIT_INTERRUPTED", "MAX_SEED", "SEED", "HAND_MIN_MM", "HAND_MAX_MM", "finite_float", "int_range", "input_file", "input_dir", "input_path",
           "output_file", "output_dir", "checked"]
