"""Fuzz suite of the error boundary (issue 21): bad input over every command.

Every case runs ``vpcalib.cli.main.main(argv)`` in-process on tiny inputs in
one workspace and asserts what the README's reliability section promises:

* exit status 2 (bad input), no traceback, exactly one line on stderr,
  naming what is wrong (the option, field or file given in the case);
* nothing left behind and nothing changed: the whole workspace (inputs, an
  older report, an older pose table) is byte-identical before and after.

Each case must be refused before any work starts; a guard (``SIGALRM``,
``VPCALIB_FUZZ_GUARD_S``, default 120 s) turns a hang into a failed case
instead of a stuck suite; it is a hang detector, not a timing assertion.
Categories (``CATEGORIES``) follow the issue's table; the README lists them
with the case count. A few subprocess cases check the real stderr of
``python -m vpcalib`` for "Traceback".
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from vpcalib.cli.main import COMMANDS, main

ROOT = Path(__file__).resolve().parent.parent
GUARD_S = int(os.environ.get("VPCALIB_FUZZ_GUARD_S", "120"))

CATEGORIES = {
    "dir-input": "a directory given where an input file is expected",
    "missing-input": "an input file that does not exist",
    "bad-output": "an output path that cannot be written or is of the wrong kind (checked before work)",
    "non-finite": "inf / nan on the command line or Infinity / NaN in an input file",
    "absurd-size": "sizes, rates, durations and counts far beyond what can be allocated or finished",
    "domain": "values outside their domain: negative seeds, zero tolerances/walkers, angles outside [0, 1]",
    "garbage-file": "binary or truncated files, wrong formats, strings for numbers, duplicate ids",
    "data-loss": "a failing run over older outputs leaves them intact",
    "hang": "inputs that made a command run without end, refused up front",
}


# --------------------------------------------------------------------------- workspace

def _fake_measurements(a_value=None):
    photos = []
    for k, chord in enumerate(["C", "G", "Am"]):
        a = [[0.3 + 0.02 * k] * 4 for _ in range(5)]
        if a_value is not None and k == 1:
            a[2][1] = a_value
        cov = [[(1e-4 if i == j else 0.0) for j in range(20)] for i in range(20)]
        photos.append({"image": f"p{k}.png", "chord": chord, "status": "ok", "a": a, "a_cov": cov})
    return {"format": "vpcalib.measurements", "version": 1, "photos": photos}


def _camera(fx="550.0", dist0="-0.08"):
    # written as text: JSON allows neither Infinity nor NaN, Python's json does
    return ('{"format": "vpcalib.camera", "version": 1, "image_size": [640, 480], '
            f'"K": [[{fx}, 0.0, 320.0], [0.0, 550.0, 240.0], [0.0, 0.0, 1.0]], '
            f'"dist": [{dist0}, 0.02, 0.0005, -0.0003, 0.0]}}')


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    w = tmp_path_factory.mktemp("fuzz")
    (w / "adir").mkdir()
    (w / "adir.json").mkdir()
    (w / "adir.h5").mkdir()
    (w / "photos").mkdir()
    import cv2
    import numpy as np

    cv2.imwrite(str(w / "photos" / "blank.png"), np.full((48, 64, 3), 128, np.uint8))  # no hand, no markers
    (w / "afile.txt").write_text("a plain file\n")
    (w / "bin.csv").write_bytes(bytes(range(256)) * 4)
    (w / "bin.json").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    (w / "trunc.json").write_text('{"format": "vpcalib.pose_table", "positions": [')
    (w / "garbage.h5").write_text("not an HDF5 file\n")
    (w / "camera.json").write_text(_camera())
    (w / "camera_inf.json").write_text(_camera(fx="Infinity"))
    (w / "camera_nan.json").write_text(_camera(dist0="NaN"))
    (w / "camera_big.json").write_text(_camera(fx="1e999"))
    (w / "meas.json").write_text(json.dumps(_fake_measurements()))
    (w / "meas_a7.json").write_text(json.dumps(_fake_measurements(7.0)))
    (w / "calib_inf.json").write_text('{"format": "vpcalib.calibration", "version": 1, "theta": [0.5, Infinity]}')
    from vpcalib.core.params import paper

    pj = paper().to_json()
    pj["a0"] = [[str(v) for v in row] for row in pj["a0"]]
    (w / "params_str.json").write_text(json.dumps(pj))
    lib = json.loads((ROOT / "vpcalib" / "data" / "chords_builtin.json").read_text())
    lib["chords"]["C"] = lib["chords"]["C"] + lib["chords"]["C"][:1]  # the C major twice: two ids 'C'
    (w / "chords_dup.json").write_text(json.dumps(lib))
    # an older report and an older pose table: must survive every failing run
    (w / "old_report" / "figures").mkdir(parents=True)
    (w / "old_report" / "report.html").write_text("<html>old report <img src='figures/00_a.png'></html>\n")
    (w / "old_report" / "report.pdf").write_bytes(b"%PDF-1.4 old\n")
    (w / "old_report" / "figures" / "00_a.png").write_bytes(b"\x89PNG old figure")
    (w / "old_table.json").write_text('{"old": "table"}\n')
    # a real pose table of two chords (the solver's compiled programs are cached)
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.io import write_json
    from vpcalib.core.table import build_table

    tab = build_table(select(load_library("builtin"), ["C", "G"]), paper(), hand_from_length(),
                      source="builtin", params_source="paper")
    write_json(w / "table.json", tab, "pose_table")
    (w / "out").mkdir()
    return w


def _snapshot(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


class _Hang(Exception):
    pass


def _run(argv, capsys):
    def on_alarm(signum, frame):
        raise _Hang(f"no answer after {GUARD_S} s (hang guard)")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(GUARD_S)
    try:
        rc = main(argv)
    except SystemExit as e:           # argparse's own exit: usage + message
        rc = e.code
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# --------------------------------------------------------------------------- the matrix

@dataclass(frozen=True)
class Case:
    category: str
    argv: tuple          # "{w}" is the workspace
    names: str           # the error line must contain this (option, field or file)
    rc: int = 2


def C(category, argv, names, rc=2):
    return Case(category, tuple(argv.split()), names, rc)


CASES = [
    # a directory where a file is expected: every command with an input file
    C("dir-input", "table --chords {w}/adir.json --out {w}/out/t.json", "adir.json"),
    C("dir-input", "table --params {w}/adir.json --out {w}/out/t.json", "adir.json"),
    C("dir-input", "voicing --progression C:1 --chords {w}/adir.json --out {w}/out/p.json", "adir.json"),
    C("dir-input", "animate --table {w}/adir.json --progression C:1 --no-video", "adir.json"),
    C("dir-input", "animate --table {w}/table.json --progression {w}/adir.json --no-video", "adir.json"),
    C("dir-input", "calibrate {w}/adir.json --out {w}/out/c.json", "adir.json"),
    C("dir-input", "calibrate {w}/meas.json --config {w}/adir.json --out {w}/out/c.json", "adir.json"),
    C("dir-input", "sample {w}/adir.json --out {w}/out/p.h5", "adir.json"),
    C("dir-input", "summarize {w}/adir.h5 --out {w}/out/s.json", "adir.h5"),
    C("dir-input", "measure {w}/photos --camera {w}/adir.json --out {w}/out/m.json", "adir.json"),
    C("dir-input", "measure {w}/photos --camera {w}/camera.json --labels {w}/adir --out {w}/out/m.json", "adir"),
    C("dir-input", "camera --points {w}/adir.json --out {w}/out/n.json", "adir.json"),
    C("dir-input", "camera {w}/photos --neck --camera {w}/adir.json --out {w}/out/n.json", "adir.json"),
    C("dir-input", "synth --player {w}/adir.json --out {w}/out/s", "adir.json"),
    C("dir-input", "board --board {w}/adir.json --out {w}/out/b", "adir.json"),
    C("dir-input", "report --measurements {w}/adir.json --out {w}/out/r", "adir.json"),
    C("dir-input", "report --measurements {w}/meas.json --table {w}/adir.json --out {w}/out/r", "adir.json"),
    # an input that is not there
    C("missing-input", "table --chords {w}/nope.json --out {w}/out/t.json", "nope.json"),
    C("missing-input", "calibrate {w}/nope.json --out {w}/out/c.json", "nope.json"),
    C("missing-input", "sample {w}/nope.json --out {w}/out/p.h5", "nope.json"),
    C("missing-input", "summarize {w}/nope.h5 --out {w}/out/s.json", "nope.h5"),
    C("missing-input", "measure {w}/nodir --camera {w}/camera.json --out {w}/out/m.json", "nodir"),
    C("missing-input", "camera {w}/nodir --board default --out {w}/out/cam.json", "nodir"),
    C("missing-input", "report --measurements {w}/meas.json --chain {w}/nope.h5 --out {w}/out/r", "nope.h5"),
    C("missing-input", "report --measurements {w}/meas.json --frames {w}/nope.json --out {w}/out/r", "nope.json"),
    # outputs checked before the work: a directory, a file as folder, under a file
    C("bad-output", "table --select C --out {w}/adir", "adir"),
    C("bad-output", "table --select C --out {w}/afile.txt/t.json", "afile.txt"),
    C("bad-output", "measure {w}/photos --camera {w}/camera.json --out {w}/adir", "adir"),
    C("bad-output", "calibrate {w}/meas.json --out {w}/adir", "adir"),
    C("bad-output", "sample {w}/calib_inf.json --out {w}/adir.h5", "adir.h5"),
    C("bad-output", "summarize {w}/garbage.h5 --out {w}/adir", "adir"),
    C("bad-output", "voicing --progression C:1 --out {w}/adir", "adir"),
    C("bad-output", "voicing --progression C:1 --out {w}/out/p.json --table-out {w}/adir", "adir"),
    C("bad-output", "animate --table {w}/table.json --progression C:1 --out {w}/adir", "adir"),
    C("bad-output", "animate --table {w}/table.json --progression C:1 --no-video --frames-out {w}/adir",
      "adir"),
    C("bad-output", "animate --table {w}/table.json --progression C:1 --png-dir {w}/afile.txt", "afile.txt"),
    C("bad-output", "synth --out {w}/afile.txt", "afile.txt"),
    C("bad-output", "board --out {w}/afile.txt", "afile.txt"),
    C("bad-output", "camera --points {w}/meas.json --out {w}/adir", "adir"),
    C("bad-output", "camera {w}/photos --board default --out {w}/out/cam.json --yaml {w}/adir", "adir"),
    C("bad-output", "report --measurements {w}/meas.json --out {w}/afile.txt", "afile.txt"),
    C("bad-output", "demo --out {w}/afile.txt", "afile.txt"),
    C("bad-output", "summarize {w}/garbage.h5 --plots {w}/afile.txt", "afile.txt"),
    # non-finite numbers, on the command line and in files
    C("non-finite", "table --select C --tolerance-mm inf --out {w}/out/t.json", "--tolerance-mm"),
    C("non-finite", "table --select C --hand-length-mm inf --out {w}/out/t.json", "--hand-length-mm"),
    C("non-finite", "table --select C --hand-length-mm nan --out {w}/out/t.json", "--hand-length-mm"),
    C("non-finite", "voicing --progression C:1 --tolerance-mm nan --out {w}/out/p.json", "--tolerance-mm"),
    C("non-finite", "measure {w}/photos --camera {w}/camera.json --sigma-px inf --out {w}/out/m.json",
      "--sigma-px"),
    C("non-finite", "measure {w}/photos --camera {w}/camera.json --hand-length-mm inf --out {w}/out/m.json",
      "--hand-length-mm"),
    C("non-finite", "synth --noise nan --out {w}/out/s", "--noise"),
    C("non-finite", "synth --blur inf --out {w}/out/s", "--blur"),
    C("non-finite", "board --dpi nan --out {w}/out/b", "--dpi"),
    C("non-finite", "animate --table {w}/table.json --progression C:1 --fps nan --no-video", "--fps"),
    C("non-finite", "animate --table {w}/table.json --progression C:1 --phi0 inf --no-video", "--phi0"),
    C("non-finite", "animate --table {w}/table.json --progression C:1 --view nan,0,1", "--view"),
    C("non-finite", "sample {w}/calib_inf.json --tau-factor inf --out {w}/out/p.h5", "--tau-factor"),
    C("non-finite", "sample {w}/calib_inf.json --laplace-weight nan --out {w}/out/p.h5", "--laplace-weight"),
    C("non-finite", "sample {w}/calib_inf.json --out {w}/out/p.h5", "Infinity"),
    C("non-finite", "measure {w}/photos --camera {w}/camera_inf.json --out {w}/out/m.json", "Infinity"),
    C("non-finite", "measure {w}/photos --camera {w}/camera_nan.json --out {w}/out/m.json", "NaN"),
    C("non-finite", "measure {w}/photos --camera {w}/camera_big.json --out {w}/out/m.json", "camera_big.json"),
    C("non-finite", "board --board 9x6:inf:18:DICT_5X5_100 --out {w}/out/b", "--board"),
    C("non-finite", "board --board 9x6:25:nan:DICT_5X5_100 --out {w}/out/b", "--board"),
    # absurd sizes
    C("absurd-size", "animate --table {w}/table.json --progression C:1 --fps 1e9 --no-video", "--fps"),
    C("absurd-size", "animate --table {w}/table.json --progression C:1e9~G:1 --no-video", "--progression"),
    C("absurd-size", "voicing --progression C:1e9~G:1 --out {w}/out/p.json", "--progression"),
    C("absurd-size", "animate --table {w}/table.json --size 100000x100000 --progression C:1", "--size"),
    C("absurd-size", "synth --blur 1e6 --out {w}/out/s", "--blur"),
    C("absurd-size", "synth --width 1000000 --height 1000000 --out {w}/out/s", "--width"),
    C("absurd-size", "synth --board-views 1000000 --out {w}/out/s", "--board-views"),
    C("absurd-size", "board --board 100000x100000:25:18:DICT_5X5_100 --out {w}/out/b", "--board"),
    C("absurd-size", "sample {w}/calib_inf.json --steps 1000000000000 --out {w}/out/p.h5", "--steps"),
    C("absurd-size", "sample {w}/calib_inf.json --walkers 100000000 --out {w}/out/p.h5", "--walkers"),
    C("absurd-size", "summarize {w}/garbage.h5 --draws 1000000000 --out {w}/out/s.json", "--draws"),
    C("absurd-size", "voicing --progression C:1 --draws 1000000000 --out {w}/out/p.json", "--draws"),
    C("absurd-size", "demo --steps 1000000000 --out {w}/out/d", "--steps"),
    C("absurd-size", "calibrate {w}/meas.json --max-iter 1000000000 --out {w}/out/c.json", "--max-iter"),
    # values outside their domain: refused, not clamped or replaced
    C("domain", "table --select C --tolerance-mm 0 --out {w}/out/t.json", "--tolerance-mm"),
    C("domain", "voicing --progression C:1 --tolerance-mm 0 --out {w}/out/p.json", "--tolerance-mm"),
    C("domain", "table --select C --hand-length-mm 1e9 --out {w}/out/t.json", "--hand-length-mm"),
    C("domain", "table --select C --hand-length-mm -185 --out {w}/out/t.json", "--hand-length-mm"),
    C("domain", "synth --seed -1 --out {w}/out/s", "--seed"),
    C("domain", "sample {w}/calib_inf.json --seed -1 --out {w}/out/p.h5", "--seed"),
    C("domain", "calibrate {w}/meas.json --seed -1 --out {w}/out/c.json", "--seed"),
    C("domain", "demo --seed -1 --out {w}/out/d", "--seed"),
    C("domain", "sample {w}/calib_inf.json --walkers 0 --out {w}/out/p.h5", "--walkers"),
    C("domain", "sample {w}/calib_inf.json --warmup 12 --out {w}/out/p.h5", ">= 16"),
    C("domain", "sample {w}/calib_inf.json --warmup -5 --out {w}/out/p.h5", "--warmup"),
    C("domain", "sample {w}/calib_inf.json --check-every 0 --out {w}/out/p.h5", "--check-every"),
    C("domain", "animate --table {w}/table.json --progression C:1 --psi0 -1 --no-video", "--psi0"),
    C("domain", "animate --table {w}/table.json --progression C:1 --fps 0 --no-video", "--fps"),
    C("domain", "calibrate {w}/meas_a7.json --out {w}/out/c.json", "meas_a7.json"),
    C("domain", "calibrate {w}/meas.json --max-iter 0 --out {w}/out/c.json", "--max-iter"),
    C("domain", "summarize {w}/garbage.h5 --thin 0 --out {w}/out/s.json", "--thin"),
    C("domain", "board --dpi 10 --out {w}/out/b", "--dpi"),
    # garbage files
    C("garbage-file", "measure {w}/photos --camera {w}/camera.json --labels {w}/bin.csv --out {w}/out/m.json",
      "bin.csv"),
    C("garbage-file", "table --chords {w}/bin.json --out {w}/out/t.json", "bin.json"),
    C("garbage-file", "animate --table {w}/trunc.json --progression C:1 --no-video", "trunc.json"),
    C("garbage-file", "summarize {w}/garbage.h5 --out {w}/out/s.json", "garbage.h5"),
    C("garbage-file", "table --params {w}/params_str.json --select C --out {w}/out/t.json", "a0"),
    C("garbage-file", "table --chords {w}/chords_dup.json --select C --out {w}/out/t.json", "chords_dup.json"),
    C("garbage-file", "camera --points {w}/bin.json --out {w}/out/n.json", "bin.json"),
    C("garbage-file", "report --measurements {w}/meas.json --chain {w}/garbage.h5 --out {w}/out/r", "garbage.h5"),
    C("garbage-file", "report --measurements {w}/meas.json --table {w}/trunc.json --out {w}/out/r", "trunc.json"),
    C("garbage-file", "report --measurements {w}/meas.json --frames {w}/afile.txt --out {w}/out/r", "afile.txt"),
    C("garbage-file", "report --measurements {w}/meas.json --plan {w}/bin.json --out {w}/out/r", "bin.json"),
    C("garbage-file", "measure {w}/photos --camera {w}/camera.json --quiet --out {w}/out/m.json", "photos"),
    # a failing run over older outputs: the older ones stay as they were
    C("data-loss", "report --measurements {w}/meas.json --chain {w}/garbage.h5 --out {w}/old_report",
      "garbage.h5"),
    C("data-loss", "report --measurements {w}/bin.json --out {w}/old_report", "bin.json"),
    C("data-loss", "table --select C --tolerance-mm 0 --out {w}/old_table.json", "--tolerance-mm"),
    # the commands added after the matrix was first written (live, view, export,
    # locate, annotate, study) declare their inputs the same way
    C("dir-input", "live --table {w}/adir.json --duration 0", "adir.json"),
    C("absurd-size", "live --table {w}/table.json --fps 1e9 --duration 0", "--fps"),
    C("domain", "live --table {w}/table.json --osc-port 70000 --duration 0", "--osc-port"),
    C("missing-input", "view {w}/nope.json --duration 0", "nope.json"),
    C("domain", "view {w}/table.json --port -1 --duration 0", "--port"),
    C("dir-input", "export {w}/adir.json --out {w}/out/h.glb", "adir.json"),
    C("bad-output", "export {w}/table.json --out {w}/out/h.txt", "h.txt"),
    C("garbage-file", "export {w}/bin.json --out {w}/out/h.glb", "bin.json"),
    C("missing-input", "locate {w}/nodir --out {w}/out/l.json", "nodir"),
    C("bad-output", "locate {w}/photos --out {w}/adir", "adir"),
    C("missing-input", "annotate {w}/nodir", "nodir"),
    C("non-finite", "annotate {w}/photos --sigma-px nan", "--sigma-px"),
    C("dir-input", "study {w}/adir.json --out {w}/out/st", "adir.json"),
    C("bad-output", "study {w}/meas.json --out {w}/afile.txt", "afile.txt"),
    C("garbage-file", "study {w}/bin.json --out {w}/out/st", "bin.json"),
    # the two hangs of the issue, refused before any work
    C("hang", "sample {w}/calib_inf.json --out {w}/out/p.h5", "$.theta[1]"),
    C("hang", "animate --table {w}/table.json --progression " + "~".join(["C:0.1", "G:0.1"] * 5000)
      + " --no-video", "--progression"),
    C("hang", "voicing --progression " + "~".join(["C:0.1", "G:0.1"] * 5000) + " --out {w}/out/p.json",
      "--progression"),
]


def _argv(case: Case, w: Path) -> list:
    # '~' in a case stands for a space inside one argument (a progression's text form)
    return [a.replace("{w}", str(w)).replace("~", " ") for a in case.argv]


def _id(case: Case) -> str:
    text = " ".join(case.argv).replace("{w}/", "")
    return f"{case.category}:{text[:70]}"


def test_every_category_and_command_is_covered():
    assert {c.category for c in CASES} == set(CATEGORIES)
    assert {c.argv[0] for c in CASES} == set(COMMANDS)
    assert len(CASES) >= 100


@pytest.mark.parametrize("case", CASES, ids=[_id(c) for c in CASES])
def test_bad_input_is_one_line_exit_2_and_nothing_changes(case, ws, capsys):
    before = _snapshot(ws)
    rc, out, err = _run(_argv(case, ws), capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert rc == case.rc, f"exit {rc}; stderr: {err[-600:]}"
    assert len(lines) == 1, f"stderr has {len(lines)} lines: {err[-600:]}"
    assert lines[0].startswith(f"vpcalib {case.argv[0]}: error: "), lines[0]
    assert case.names in lines[0], f"{case.names!r} not named in: {lines[0]}"
    assert _snapshot(ws) == before, "the workspace changed: leftovers, a modified input or a lost output"


# --------------------------------------------------------------------------- numbers, generated

def _numeric_options():
    """(command, option) for every option whose value is a number."""
    from vpcalib.cli.main import build_parser

    out = []
    for name in COMMANDS:
        parser = build_parser(name)
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        p = sub.choices[name]
        for a in p._actions:
            if a.option_strings and (a.type in (int, float) or getattr(a.type, "numeric", False)):
                out.append((name, a.option_strings[0]))
    return out


#: the inputs each command needs before its numbers matter (valid, tiny)
_BASE = {"synth": "--out {w}/out/s", "board": "--out {w}/out/b", "camera": "--points {w}/meas.json --out {w}/out/n.json",
         "measure": "{w}/photos --camera {w}/camera.json --out {w}/out/m.json",
         "calibrate": "{w}/meas.json --out {w}/out/c.json", "sample": "{w}/calib_inf.json --out {w}/out/p.h5",
         "summarize": "{w}/garbage.h5 --out {w}/out/s.json", "table": "--select C --out {w}/out/t.json",
         "voicing": "--progression C:1 --out {w}/out/p.json",
         "animate": "--table {w}/table.json --progression C:1 --no-video",
         "report": "--measurements {w}/meas.json --out {w}/out/r", "demo": "--out {w}/out/d",
         "live": "--table {w}/table.json --duration 0", "view": "{w}/table.json --duration 0",
         "export": "{w}/table.json --out {w}/out/h.glb", "locate": "{w}/photos --out {w}/out/l.json",
         "annotate": "{w}/photos", "study": "{w}/meas.json --out {w}/out/st"}


def test_numeric_options_are_found():
    opts = _numeric_options()
    assert len(opts) >= 30, opts
    assert {c for c, _ in opts} >= {"synth", "board", "measure", "calibrate", "sample", "summarize", "table",
                                    "voicing", "animate", "demo"}


def test_no_number_option_takes_a_non_finite_value(ws, capsys):
    """Every numeric option of every command refuses nan, inf, -inf and 1e999, naming itself."""
    bad = []
    for cmd, opt in _numeric_options():
        for value in ("nan", "inf", "-inf", "1e999"):
            argv = [cmd, opt, value] + _BASE[cmd].replace("{w}", str(ws)).split()
            before = _snapshot(ws)
            rc, out, err = _run(argv, capsys)
            lines = [ln for ln in err.splitlines() if ln.strip()]
            if rc != 2 or len(lines) != 1 or opt not in lines[0] or _snapshot(ws) != before:
                bad.append(f"{cmd} {opt} {value}: exit {rc}: {err[-200:]!r}")
    assert not bad, "\n".join(bad)


def test_generated_bad_numbers_are_refused_naming_the_option(ws, capsys):
    """Hypothesis: any option, any text that is not a number in its range."""
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    opts = _numeric_options()

    texts = st.one_of(st.sampled_from(["", "x", "1,5", "0x10", "1e", "--", "½", "1 2", "١"]),
                      st.text(alphabet="abcXYZ;:!", min_size=1, max_size=6))

    @hypothesis.settings(max_examples=60, deadline=None, database=None,
                         suppress_health_check=list(hypothesis.HealthCheck))
    @hypothesis.given(st.sampled_from(opts), texts)
    def check(opt, text):
        cmd, name = opt
        argv = [cmd, f"{name}={text}"] + _BASE[cmd].replace("{w}", str(ws)).split()
        rc, out, err = _run(argv, capsys)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1 and name in lines[0], (argv, rc, err)

    check()


# --------------------------------------------------------------------------- real processes

@pytest.mark.parametrize("argv", [
    ["table", "--chords", "{w}/adir.json"],
    ["animate", "--table", "{w}/table.json", "--progression", "C:1", "--fps", "1e9", "--no-video"],
    ["report", "--measurements", "{w}/meas.json", "--chain", "{w}/garbage.h5", "--out", "{w}/old_report"],
])
def test_real_process_stderr_has_no_traceback(argv, ws):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    env.pop("VPCALIB_DEBUG", None)
    before = _snapshot(ws)
    r = subprocess.run([sys.executable, "-m", "vpcalib"] + [a.replace("{w}", str(ws)) for a in argv],
                       capture_output=True, text=True, env=env, timeout=300, cwd=ws / "out")
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert _snapshot(ws) == before


def test_debug_shows_the_traceback(ws):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", VPCALIB_DEBUG="1")
    r = subprocess.run([sys.executable, "-m", "vpcalib", "table", "--select", "C", "--tolerance-mm", "0",
                        "--out", str(ws / "out" / "t.json")],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode != 0 and "Traceback" in r.stderr, r.stderr
