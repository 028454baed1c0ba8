"""`vpcalib table`: output schema, summary, the chords-db file, and bad input."""
import json
import subprocess
import sys

import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.chords import analyse, load_library
from vpcalib.core.io import read_json


def _run(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_table_subset_writes_valid_table(tmp_path, capsys):
    out = tmp_path / "t.json"
    code, stdout, _ = _run(["table", "--select", "C,F,G@1", "--out", str(out), "--quiet"], capsys)
    assert code == 0
    table = read_json(out, "pose_table")  # validates
    assert [p["id"] for p in table["positions"]] == ["C", "F", "G@1"]
    assert "3 positions: 3 ok" in stdout
    for p in table["positions"]:
        assert p["status"] == "ok" and max(p["tip_error_mm"].values()) < 1.0
        assert np.asarray(p["landmarks_mm"]).shape == (21, 3)
    assert table["params"]["alpha"][1][2] == 10.0


def _write(tmp_path, name, obj):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return str(p)


GOOD_POS = {"frets": [-1, 3, 2, 0, 1, 0], "fingers": [0, 3, 2, 0, 1, 0], "baseFret": 1, "barres": []}


@pytest.mark.parametrize("case, content, field", [
    ("malformed", "{not json", "not valid JSON"),
    ("schema", {"chords": {"C": [{"key": "C", "positions": [GOOD_POS]}]}}, "$.chords.C[0]"),
    ("negative fret", {"chords": {"C": [{"key": "C", "suffix": "major", "positions": [
        dict(GOOD_POS, frets=[-2, 3, 2, 0, 1, 0])]}]}}, "$.chords.C[0].positions[0].frets[0]"),
])
def test_bad_chord_files(tmp_path, capsys, case, content, field):
    path = _write(tmp_path, "lib.json", content)
    code, _, err = _run(["table", "--chords", path, "--out", str(tmp_path / "o.json")], capsys)
    assert code == 2
    assert path in err and field in err and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err
    assert not (tmp_path / "o.json").exists()


def test_unknown_chord_name(tmp_path, capsys):
    code, _, err = _run(["table", "--select", "C,Hm7", "--out", str(tmp_path / "o.json")], capsys)
    assert code == 2 and "unknown chord 'Hm7'" in err and len(err.strip().splitlines()) == 1


def test_params_file_missing_weight(tmp_path, capsys):
    from vpcalib.core.params import paper
    d = paper().to_json()
    del d["beta"]
    path = _write(tmp_path, "params.json", {"params": d})
    code, _, err = _run(["table", "--params", path, "--select", "C", "--out", str(tmp_path / "o.json")],
                        capsys)
    assert code == 2 and path in err and "$.params.beta" in err and "missing weight 'beta'" in err


def test_cli_error_has_no_traceback_in_subprocess(tmp_path):
    path = _write(tmp_path, "lib.json", "[1, 2")
    r = subprocess.run([sys.executable, "-m", "vpcalib", "table", "--chords", path],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and path in r.stderr


def test_invalid_positions_get_reasons(neck):
    from vpcalib.core.chords import ChordPosition
    cases = {
        "finger on open": ((0, 2, 2, 0, 0, 0), (1, 2, 3, 0, 0, 0), "open string 6"),
        "finger on muted": ((-1, 3, 2, 0, 1, 0), (1, 3, 2, 0, 1, 0), "muted string 6"),
        "no finger": ((-1, 3, 2, 0, 1, 0), (0, 3, 0, 0, 1, 0), "has no finger"),
        "two frets": ((-1, 3, 2, 0, 1, 0), (0, 1, 2, 0, 1, 0), "two frets"),
        "span": ((1, -1, -1, -1, -1, 8), (1, 0, 0, 0, 0, 4), "span of 7 frets"),
    }
    for name, (frets, fingers, msg) in cases.items():
        an = analyse(ChordPosition(name, 0, frets, fingers), neck)
        assert an.status == "invalid" and msg in an.message, (name, an.message)


def test_chords_db_all_positions_analysed_and_a_sample_solves(shared_dir, neck, tmp_path, capsys):
    """The published chord database reads as is; every position gets a verdict;
    a deterministic sample of it solves to finite values (the full run is
    `vpcalib table --chords ../shared/data/chords-db/guitar.json`)."""
    path = shared_dir / "data" / "chords-db" / "guitar.json"
    lib = load_library(path)
    assert len(lib) == 3283
    verdicts = [analyse(p, neck) for p in lib]
    invalid = [v for v in verdicts if v.status == "invalid"]
    assert 0 < len(invalid) < 100 and all(v.message for v in invalid)
    ids = ",".join(p.id for p in lib[::103])
    out = tmp_path / "db.json"
    code, stdout, _ = _run(["table", "--chords", str(path), "--select", ids, "--out", str(out),
                            "--quiet"], capsys)
    table = read_json(out, "pose_table")
    # written but flagged where the paper's model does not press some (invalid ones are the library's)
    assert code == (3 if any(p["status"] == "unreachable" for p in table["positions"]) else 0)
    solved = [p for p in table["positions"] if p["status"] != "invalid"]
    assert len(solved) >= 25
    assert all(np.all(np.isfinite(p["a"])) and np.isfinite(p["energy"]) for p in solved)
    assert sum(p["status"] == "ok" for p in solved) >= 0.8 * len(solved)


def test_fingers_inside_the_board_are_reported_not_hidden(tmp_path, capsys):
    """The energy has no clearance term: a free finger's minimum can sit in the wood. Each
    position reports its deepest finger joint inside the board, and the summary counts them."""
    import json

    import numpy as np

    from vpcalib.cli.main import main
    from vpcalib.core.neck import BOARD_BELOW_STRINGS_MM, NeckGeometry

    neck = NeckGeometry()
    x = float(neck.fret_x(3))
    depth = neck.depth_inside_board_mm([[x, 0.0, -12.0], [x, 0.0, -3.0], [x, 40.0, -12.0], [-5.0, 0.0, -12.0]])
    assert np.allclose(depth, [12.0 - BOARD_BELOW_STRINGS_MM, 0.0, 0.0, 0.0])   # over the board only
    assert main(["table", "--chords", "builtin", "--params", "paper", "--out", str(tmp_path / "t.json")]) == 0
    out = capsys.readouterr().out
    t = json.loads((tmp_path / "t.json").read_text())
    ok = [e for e in t["positions"] if e["status"] != "invalid"]
    # spelled out apart from NeckGeometry: finger joints over the board, > 5 mm under the strings
    last = float(neck.fret_x(neck.n_frets))
    for e in ok:
        x, y, z = np.asarray(e["landmarks_mm"])[5:].T
        half = 0.5 * (neck.width_nut_mm + x / last * (neck.width_body_mm - neck.width_nut_mm))
        over = (x > 0) & (x < last) & (np.abs(y) < half)
        want = max([0.0] + list(-5.0 - z[over & (z < -5.0)]))
        assert np.isclose(e["inside_board_mm"], want, atol=1e-3), e["id"]
    n = sum(e["inside_board_mm"] > 0 for e in ok)
    assert t["summary"]["inside_board"] == n > 0 and f"{n} with a finger joint inside the fretboard" in out


def _calibration_like(tmp_path, hand_mm):
    # what `vpcalib table --params` reads of a calibration.json: its format, params and hand
    from vpcalib.core.hand import hand_from_length
    from vpcalib.core.params import paper

    return _write(tmp_path, "cal.json", {"format": "vpcalib.calibration", "version": 1,
                                         "params": paper().to_json(), "hand": hand_from_length(hand_mm).to_json()})


def test_hand_length_over_a_calibrated_hand_is_obeyed_loudly(tmp_path, capsys):
    """--hand-length-mm with a calibration.json replaced the calibrated hand without a word: it is
    still obeyed (an explicit flag), with one WARNING line naming both lengths, even with --quiet."""
    cal = _calibration_like(tmp_path, 192.0)
    out = tmp_path / "t.json"
    code, _, err = _run(["table", "--params", cal, "--hand-length-mm", "170", "--select", "C", "--out", str(out),
                         "--quiet"], capsys)
    assert code == 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("WARNING: the calibrated hand of"), lines
    assert "192.0 mm, replaced by --hand-length-mm 170" in lines[0]
    from vpcalib.core.hand import HandGeometry, hand_length_of

    assert hand_length_of(HandGeometry.from_json(read_json(out, "pose_table")["hand"])) == pytest.approx(170.0)
    code, _, err = _run(["table", "--params", cal, "--select", "C", "--out", str(out), "--quiet"], capsys)
    assert code == 0 and err == ""                 # the calibrated hand, nothing to say


def test_a_pose_table_as_params_is_refused_as_a_wrong_kind(tmp_path, capsys):
    """A pose table given as --params was read for its embedded params and hand: refused now, one
    line in core.io.validate's wrong-kind form naming where its parameters came from."""
    table = tmp_path / "t.json"
    assert _run(["table", "--select", "C", "--out", str(table), "--quiet"], capsys)[0] == 0
    out = tmp_path / "again.json"
    code, _, err = _run(["table", "--params", str(table), "--select", "C", "--out", str(out), "--quiet"], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert f"{table}: $.format: is a vpcalib.pose_table file, not a params file" in lines[0]
    assert "parameters came from paper" in lines[0] and not out.exists()


def test_a_second_table_into_the_same_out_is_refused(tmp_path, capsys, locked_by_another_process):
    """Two `vpcalib table` runs writing one --out both said "wrote" (the last writer's table kept):
    while one holds the output's lock, another is refused in one line (exit 2), before it solves,
    and writes nothing; once the holder is gone it runs, and leaves no lock file behind."""
    out = tmp_path / "t.json"
    with locked_by_another_process(out) as pid:
        code, stdout, err = _run(["table", "--select", "C", "--out", str(out)], capsys)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, lines
        assert f"another vpcalib process ({pid}@" in lines[0] and "is writing this pose table" in lines[0]
        assert "solving" not in err and not out.exists() and "wrote" not in stdout
        # the warning of an input (a hand length over a calibrated hand) waits for the lock too
        code, _, err = _run(["table", "--params", _calibration_like(tmp_path, 192.0), "--hand-length-mm", "170",
                             "--select", "C", "--out", str(out)], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and "WARNING" not in err, err
        (tmp_path / "cal.json").unlink()
    code, stdout, _ = _run(["table", "--select", "C", "--out", str(out), "--quiet"], capsys)
    assert code == 0 and f"wrote {out}" in stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.json"]
