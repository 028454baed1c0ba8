"""An output given the path of an input (or of another output) is refused before any work:
exit 2, one line, the input unchanged (it used to be written over, with "wrote ... " and exit 0)."""
import os

import pytest

from vpcalib.cli.main import main

CASES = [
    ("calibrate", ["calibrate", "{d}/m.json", "--out", "{d}/m.json"], "m.json"),
    ("table", ["table", "--chords", "builtin", "--params", "{d}/c.json", "--out", "{d}/c.json"], "c.json"),
    ("summarize", ["summarize", "{d}/p.h5", "--out", "{d}/p.h5"], "p.h5"),
    ("animate", ["animate", "--table", "{d}/t.json", "--progression", "C:1 G:1", "--frames-out", "{d}/t.json",
                 "--no-video"], "t.json"),
    ("a relative spelling", ["calibrate", "{d}/m.json", "--out", "{d}/sub/../m.json"], "m.json"),
    ("a hard link", ["calibrate", "{d}/m.json", "--out", "{d}/link.json"], "m.json"),
]


@pytest.mark.parametrize("argv,victim", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_output_over_an_input_is_refused(tmp_path, capsys, argv, victim):
    (tmp_path / "sub").mkdir()
    for name in ("m.json", "c.json", "p.h5", "t.json"):
        (tmp_path / name).write_bytes(b'{"kept": true}')
    os.link(tmp_path / "m.json", tmp_path / "link.json")
    rc = main([a.format(d=tmp_path) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "also an input" in err[0], err
    assert (tmp_path / victim).read_bytes() == b'{"kept": true}'


def test_two_outputs_on_one_file_are_refused(tmp_path, capsys):
    rc = main(["voicing", "--progression", "C G", "--out", str(tmp_path / "v.json"),
               "--table-out", str(tmp_path / "v.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "same file" in err[0]
    assert not (tmp_path / "v.json").exists()


def test_sample_wants_an_h5_chain_and_resume_wants_one_there(tmp_path, capsys):
    """sample --out q.json wrote an HDF5 file named .json (then read back as 'not a text file');
    --resume on a path with no chain started a new chain without a word (a typo's effect)."""
    (tmp_path / "cal.json").write_text("{}")
    rc = main(["sample", str(tmp_path / "cal.json"), "--out", str(tmp_path / "q.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and ".h5" in err[0]
    rc = main(["sample", str(tmp_path / "cal.json"), "--out", str(tmp_path / "typo.h5"), "--resume"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no chain to resume" in err[0]
    assert not (tmp_path / "typo.h5").exists()


def test_a_file_of_another_kind_says_which_kind_it_is(tmp_path, capsys):
    """A pose table given where measurements are wanted used to get the first schema violation
    ("'photos' is a required property"); it now says what the file is and what writes the one
    wanted."""
    (tmp_path / "t.json").write_text('{"format": "vpcalib.pose_table", "version": 1}')
    rc = main(["calibrate", str(tmp_path / "t.json"), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "is a vpcalib.pose_table file, not a measurements file" in err[0] and "vpcalib measure" in err[0]
    # a file of the wanted kind with a bad field still names the field
    (tmp_path / "m.json").write_text('{"format": "vpcalib.measurements", "version": 1}')
    rc = main(["calibrate", str(tmp_path / "m.json"), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "photos" in err[0] and "not a" not in err[0]
