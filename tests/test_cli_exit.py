"""The CLI's process entry point (``vpcalib.cli.main.entry``): a FAST_EXIT command
ends the process with ``os._exit`` after flushing; its output must still be whole."""
import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

cli = importlib.import_module("vpcalib.cli.main")  # the module (the package exports main, the function)

ROOT = Path(__file__).resolve().parent.parent


def _run(argv, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    env.pop("VPCALIB_DEBUG", None)
    # pipes: stdout is block-buffered, so an unflushed summary would be lost
    return subprocess.run([sys.executable, "-m", "vpcalib"] + argv, capture_output=True, text=True,
                          env=env, timeout=600, cwd=cwd)


def test_fast_exit_commands_are_commands():
    assert cli.FAST_EXIT and cli.FAST_EXIT <= set(cli.COMMANDS)


def test_table_process_writes_and_prints_everything(tmp_path):
    out = tmp_path / "t.json"
    r = _run(["table", "--select", "C", "--out", str(out)], tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.rstrip().endswith(f"wrote {out}"), r.stdout
    assert "1 positions: 1 ok" in r.stdout
    assert "solving: 1/1" in r.stderr
    table = json.loads(out.read_text())
    assert [e["id"] for e in table["positions"]] == ["C"]
    assert not [p for p in tmp_path.iterdir() if p.name != "t.json"]  # no temporary left


def test_table_process_bad_input_exit_status(tmp_path):
    r = _run(["table", "--select", "nosuch", "--out", str(tmp_path / "t.json")], tmp_path)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("vpcalib table: error:"), r.stderr
    assert not (tmp_path / "t.json").exists()


def test_main_in_process_returns_instead_of_exiting(tmp_path):
    # main() is what tests and scripts call: it must never end the process
    assert cli.main(["table", "--select", "nosuch", "--out", str(tmp_path / "t.json")]) == 2


def test_entry_of_other_commands_exits_normally(capsys):
    with pytest.raises(SystemExit) as e:
        cli.entry([])  # no command: the help, then the ordinary exit
    assert e.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_a_ctrl_c_inside_a_gc_callback_prints_nothing_and_stops_the_output(tmp_path, capsys, monkeypatch):
    """Ctrl-C handled while a garbage-collector callback runs (as JAX's ``_xla_gc_callback``
    does): raising there would only print "Exception ignored in ..." with a traceback, so the
    handler sets the flag and returns; the run stops at its next check (exit 130, no output)."""
    import gc
    import sys

    import vpcalib.cli.table as cli_table
    from vpcalib.cli.main import _on_sigint, main

    real = cli_table.build_table
    unraisable = []

    def in_gc(*a, **k):
        def callback(phase, info):
            if phase == "start":
                _on_sigint(2, sys._getframe())      # what Ctrl-C runs, in the callback's frame

        gc.callbacks.append(callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(callback)
        return real(*a, **k)

    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(cli_table, "build_table", in_gc)
    out = tmp_path / "t.json"
    rc = main(["table", "--select", "C", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert unraisable == [] and "Exception ignored" not in err
    assert rc == 130 and "interrupted" in err and not out.exists()


def test_a_lost_ctrl_c_still_stops_the_output(tmp_path, capsys, monkeypatch):
    """A Ctrl-C whose KeyboardInterrupt Python dropped (raised inside JAX's gc callback: "Exception
    ignored in ...") let the run go on, write its output and exit 0. The handler also sets a flag:
    no output is published, exit 130."""
    import vpcalib.cli.table as cli_table
    from vpcalib.cli.main import _on_sigint, main

    real = cli_table.build_table

    def swallowed(*a, **k):
        try:
            _on_sigint(2, None)             # what Ctrl-C runs ...
        except KeyboardInterrupt:
            pass                            # ... and a callback that ate its exception
        return real(*a, **k)

    monkeypatch.setattr(cli_table, "build_table", swallowed)
    out = tmp_path / "t.json"
    rc = main(["table", "--select", "C", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 130 and "interrupted" in err and not out.exists()
    assert not [p for p in tmp_path.iterdir()]                      # no temporary left either
    monkeypatch.setattr(cli_table, "build_table", real)
    assert main(["table", "--select", "C", "--out", str(out), "--quiet"]) == 0 and out.exists()   # the next run
