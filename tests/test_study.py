"""vpcalib study: 4 synthetic players on a LocalCluster of 2 workers.

One slow test walks the issue's list on one set of compiled programs (the
workers share the compile cache of a serial reference run, same flags):
all finished and equal to each player run alone; a worker killed mid-study
changes nothing; a rerun skips finished stages (stamps and outputs keep their
mtimes) and reruns a stage whose input changed. Cheap tests: a bad study
file is refused before anything starts.
"""
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.study.spec import load_study

ROOT = Path(__file__).resolve().parent.parent
CHORDS = ["C", "G"]
N_PLAYERS = 4
SHARING = {"a0": "fixed", "alpha": "hand", "beta": "hand", "gamma": "fixed", "eta": "fixed",
           "palm_kappa": "hand", "palm_offset": "fixed"}
SETTINGS = {"calibrate": {"config": {"sharing": SHARING}, "max_iter": 4},
            "sample": {"steps": 12, "walkers": 8, "warmup": 0, "move": "mixed", "check_every": 6,
                       "tau_factor": 1e6, "summary_draws": 8},
            "table": {"select": CHORDS, "draws": 4}}


def _measurements(k: int, noise_deg: float = 1.5) -> dict:
    import vpcalib.calibration as cal
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.player import random_player

    return cal.synthetic_measurements(random_player(10 + k), select(load_library("builtin"), CHORDS),
                                      noise_deg, k)


def _study_file(folder: Path, n: int = N_PLAYERS) -> Path:
    from vpcalib.core.io import write_json

    folder.mkdir(parents=True, exist_ok=True)
    players = []
    for k in range(n):
        write_json(folder / f"m{k}.json", _measurements(k), "measurements")
        players.append({"name": f"p{k}", "measurements": f"m{k}.json"})
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["calibrate", "sample", "table"],
           "settings": SETTINGS, "players": players}
    (folder / "study.json").write_text(json.dumps(doc, indent=1))
    return folder / "study.json"


# ------------------------------------------------------------------ refused up front

def test_missing_folder_and_unknown_stage_refused_before_anything(tmp_path):
    base = {"format": "vpcalib.study", "version": 1, "stages": ["measure", "calibrate"],
            "players": [{"name": "a", "photos": "nowhere", "camera": "cam.json"}]}
    (tmp_path / "cam.json").write_text("{}")
    (tmp_path / "s.json").write_text(json.dumps(base))
    with pytest.raises(InputError, match=r"photo folder .*nowhere not found") as e:
        load_study(tmp_path / "s.json")
    assert e.value.field == "$.players[0].photos"
    (tmp_path / "s.json").write_text(json.dumps(dict(base, stages=["measure", "calibrat"])))
    with pytest.raises(InputError, match="unknown stage.*calibrat") as e:
        load_study(tmp_path / "s.json")
    assert e.value.field == "$.stages"
    (tmp_path / "s.json").write_text(json.dumps(dict(base, stages=["sample"])))
    with pytest.raises(InputError, match="'sample' needs 'calibrate'"):
        load_study(tmp_path / "s.json")


def test_cli_prints_one_line_and_starts_no_cluster(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps({"format": "vpcalib.study", "version": 1, "stages": ["table2"],
                                                  "players": [{"name": "a", "measurements": "m.json"}]}))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "vpcalib", "study", str(tmp_path / "s.json"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "unknown stage(s) table2" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


#: The smallest measurements file its schema accepts (the checks up front read it; calibrate refuses it).
EMPTY_MEASUREMENTS = {"format": "vpcalib.measurements", "version": 1, "photos": []}


def test_settings_and_players_checked(tmp_path):
    (tmp_path / "m.json").write_text(json.dumps(EMPTY_MEASUREMENTS))
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["calibrate"],
           "players": [{"name": "a", "measurements": "m.json"}, {"name": "a", "measurements": "m.json"}]}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="used twice"):
        load_study(tmp_path / "s.json")
    doc["players"] = doc["players"][:1]
    doc["settings"] = {"sample": {"stepz": 3}}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="unknown setting.*stepz"):
        load_study(tmp_path / "s.json")
    doc["settings"] = {}
    doc["players"] = [{"name": "a", "measurements": "missing.json"}]
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="measurements file .*missing.json not found"):
        load_study(tmp_path / "s.json")


def test_a_players_file_of_the_wrong_kind_is_refused_before_anything(tmp_path):
    """A pose table given as a player's measurements, or as a photo player's camera: one line naming
    the file and where the study gives it, exit 2, no cluster started, nothing written (it was a
    failed calibrate stage and exit 1, after the other players ran)."""
    (tmp_path / "m.json").write_text(json.dumps(EMPTY_MEASUREMENTS))
    (tmp_path / "t.json").write_text(json.dumps({"format": "vpcalib.pose_table", "version": 1}))
    (tmp_path / "ph").mkdir()
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["calibrate"],
           "players": [{"name": "ok", "measurements": "m.json"}, {"name": "a", "measurements": "t.json"}]}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="is a vpcalib.pose_table file, not a measurements file") as e:
        load_study(tmp_path / "s.json")
    assert e.value.path == str(tmp_path / "t.json") and "$.players[1].measurements" in e.value.fix
    cam = dict(doc, stages=["measure", "calibrate"], players=[{"name": "b", "photos": "ph", "camera": "t.json"}])
    (tmp_path / "s2.json").write_text(json.dumps(cam))
    with pytest.raises(InputError, match="not a camera file") as e:
        load_study(tmp_path / "s2.json")
    assert e.value.path == str(tmp_path / "t.json") and "$.players[0].camera" in e.value.fix
    r = subprocess.run([sys.executable, "-m", "vpcalib", "study", str(tmp_path / "s.json"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stdout + r.stderr
    assert str(tmp_path / "t.json") in r.stderr and "not a measurements file" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


# ------------------------------------------------------------------ the study itself

def _serial_reference(study_path: Path, out: Path) -> None:
    """Each player alone, one after the other, in a fresh process with the workers' environment
    (same XLA flags, hence the same compiled programs and cache entries)."""
    from vpcalib.study.cluster import worker_env

    env = dict(os.environ, PYTHONPATH=str(ROOT), **worker_env())
    code = ("import sys; from vpcalib.study.spec import load_study; from vpcalib.study.run import "
            "run_study_serial; run_study_serial(load_study(sys.argv[1]), sys.argv[2])")
    subprocess.run([sys.executable, "-c", code, str(study_path), str(out)], check=True, env=env, timeout=3000)


def _numbers(d: Path) -> dict:
    """The numeric content of a player's outputs (paths and wall times left out)."""
    from vpcalib.sampling.chain import read_chain

    cal = read_json(d / "calibration.json", "calibration")
    chain, lp = read_chain(d / "posterior.h5")
    post = read_json(d / "posterior.json", "posterior_summary")
    table = read_json(d / "table.json", "pose_table")
    return {"theta": np.array(cal["theta"]["values"]), "cov": np.array(cal["covariance"]),
            "resid": np.array([r["a_pred"] for r in cal["residuals"]]), "chain": chain, "lp": lp,
            "draws": np.array(post["draws"]),
            "table_a": np.array([e["a"] for e in table["positions"]]),
            "table_q05": np.array([e["a_q05"] for e in table["positions"]])}


def _assert_same(a: dict, b: dict, who: str) -> None:
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-12, err_msg=f"{who}: {k}")


def _mtimes(out: Path) -> dict:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "study_summary.json"}


def _kill_first_sampler(out: Path, killed: list, stop: threading.Event) -> None:
    # a worker process is killed (SIGKILL) while it runs a player's sampler: as soon
    # as its chain file appears (mid-chain if the race is won), else soon after it started
    seen = {}
    while not stop.is_set():
        for st in sorted(out.glob("p*/stamps/sample.started.json")):
            seen.setdefault(st, time.monotonic())
            if not (st.parent.parent / "posterior.h5").exists() and time.monotonic() - seen[st] < 30:
                continue
            try:
                pid = json.loads(st.read_text())["pid"]
                os.kill(pid, signal.SIGKILL)
            except (OSError, ValueError, KeyError):
                continue
            killed.append((st.parent.parent.name, pid))
            return
        time.sleep(0.05)


@pytest.mark.slow
def test_study_on_two_workers_equals_players_alone_survives_a_kill_and_resumes(tmp_path):
    from vpcalib.core.io import validate, write_json
    from vpcalib.study.cluster import start_client
    from vpcalib.study.run import run_study

    study_path = _study_file(tmp_path / "in")
    study = load_study(study_path)
    ref = tmp_path / "alone"
    _serial_reference(study_path, ref)

    out = tmp_path / "out"
    client, cluster = start_client("local", 2)
    try:
        killed, stop = [], threading.Event()
        th = threading.Thread(target=_kill_first_sampler, args=(out, killed, stop), daemon=True)
        th.start()
        res = run_study(study, out, client)
        stop.set()
        th.join()

        # every player finished, each stage once, equal to the player alone
        assert killed, "no worker was killed"
        s = read_json(out / "study_summary.json", "study_summary")
        assert s["n_finished"] == N_PLAYERS and [p["name"] for p in s["players"]] == [f"p{k}" for k in range(4)]
        assert len(res.results) == N_PLAYERS * 3
        assert all(r.status == "ran" for r in res.results.values()), res.results
        victim = killed[0][0]
        for k in range(N_PLAYERS):
            _assert_same(_numbers(ref / f"p{k}"), _numbers(out / f"p{k}"), f"p{k}")
        # no corrupt or stray file: every JSON output validates, no temporary left
        for d in sorted(out.glob("p*")):
            for name, schema in (("calibration.json", "calibration"), ("posterior.json", "posterior_summary"),
                                 ("table.json", "pose_table")):
                validate(json.loads((d / name).read_text()), schema, path=d / name)
            assert not list(d.rglob("*.tmp")) and not list(d.rglob("*.error.json"))
            assert sorted(p.name for p in d.glob("stamps/*.json")) == \
                ["calibrate.json", "sample.json", "sample.started.json", "table.json"]
        # the population view has every parameter of every player
        pop = s["population"]
        assert pop and all(e["n_players"] == N_PLAYERS for e in pop)
        assert all(r["interval"] == "posterior 90%" for e in pop for r in e["players"])
        assert victim in {p["name"] for p in s["players"]}

        # rerun: nothing recomputed, no file touched
        before = _mtimes(out)
        res2 = run_study(study, out, client)
        assert {r.status for r in res2.results.values()} == {"up-to-date"}
        assert _mtimes(out) == before

        # a sampler stopped before its summary (no stamp): the rerun resumes the stored chain
        (out / "p1" / "stamps" / "sample.json").unlink()
        (out / "p1" / "posterior.json").unlink()
        res_r = run_study(study, out, client)
        assert res_r.results[("p1", "sample")].status == "ran" and res_r.results[("p1", "sample")].resumed
        assert res_r.results[("p1", "table")].status == "up-to-date"     # same posterior.json again
        _assert_same(_numbers(ref / "p1"), _numbers(out / "p1"), "p1 resumed")
        before = _mtimes(out)

        # a player's input changed: its stages run again, the others are kept
        write_json(study_path.parent / "m2.json", _measurements(2, noise_deg=2.5), "measurements")
        res3 = run_study(study, out, client)
        st = {(p, s_): r.status for (p, s_), r in res3.results.items()}
        assert all(st[("p2", x)] == "ran" for x in ("calibrate", "sample", "table"))
        assert all(v == "up-to-date" for (p, _), v in st.items() if p != "p2")
        after = _mtimes(out)
        assert {k for k in after if after[k] != before.get(k)} >= {"p2/calibration.json", "p2/table.json"}
        assert all(after[k] == before[k] for k in before if not k.startswith("p2/"))
        assert not np.allclose(_numbers(out / "p2")["theta"], _numbers(ref / "p2")["theta"], atol=1e-9)
    finally:
        client.close()
        cluster.close()


@pytest.mark.slow
def test_cli_records_a_failed_player_and_the_rest_goes_on(tmp_path):
    # the command end to end on a LocalCluster of one worker (the workers' flags: the
    # compiled programs of the test above are in the cache)
    study_path = _study_file(tmp_path / "in", n=1)
    doc = json.loads(study_path.read_text())
    # a measurements file that passes the checks up front and fails calibrate on its data (no chords)
    (study_path.parent / "bad.json").write_text(json.dumps(EMPTY_MEASUREMENTS))
    doc["players"].insert(0, {"name": "bad", "measurements": "bad.json"})
    doc["stages"] = ["calibrate", "table"]
    study_path.write_text(json.dumps(doc))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "vpcalib", "study", str(study_path), "--out", str(tmp_path / "out"),
                        "--workers", "1", "--quiet"], capture_output=True, text=True, env=env, timeout=2400)
    assert r.returncode == 3, r.stdout + r.stderr          # partial: written, the failed player listed
    assert "dask dashboard" in r.stderr and "1 of 2 players finished" in r.stdout, r.stdout + r.stderr
    assert "player bad: calibrate failed:" in r.stdout and "bad.json" in r.stdout
    s = read_json(tmp_path / "out" / "study_summary.json", "study_summary")
    assert [p["status"] for p in s["players"]] == ["failed", "finished"]
    assert [st["status"] for st in s["players"][0]["stages"]] == ["failed", "blocked"]
    assert "bad.json" in s["players"][0]["stages"][0]["message"]
    assert (tmp_path / "out" / "bad" / "stamps" / "calibrate.error.json").exists()
    assert (tmp_path / "out" / "p0" / "table.json").exists()
    assert s["population"] and all(e["players"][0]["interval"] == "laplace 90%" or e["players"][0]["lo"] is None
                                   for e in s["population"])


def test_report_study_draws_the_population(tmp_path):
    # a hand-made summary (the report takes the JSON, not the study stage)
    from vpcalib.core.io import write_json

    rows = lambda off: [{"player": f"p{k}", "value": off + 0.1 * k, "std_error": 0.05, "median": off + 0.1 * k,  # noqa: E731
                         "lo": off + 0.1 * k - 0.08, "hi": off + 0.1 * k + 0.08, "interval": "posterior 90%"}
                        for k in range(3)]
    pop = [{"name": n, "n_players": 3, "mean": off + 0.1, "sd": 0.1, "min": off, "max": off + 0.2,
            "players": rows(off)} for n, off in (("log_alpha[hand]", -1.0), ("log_beta[hand]", 1.0))]
    players = [{"name": f"p{k}", "status": "finished" if k < 2 else "failed", "dir": str(tmp_path / f"p{k}"),
                "stages": [{"name": "calibrate", "status": "ran", "seconds": 3.0, "message": ""}],
                "headline": {"fit_rms_deg": 1.2, "heldout_rms_deg": None}, "files": {}} for k in range(3)]
    doc = {"format": "vpcalib.study_summary", "version": 1, "study": "s.json", "out_dir": str(tmp_path),
           "stages": ["calibrate"], "scheduler": "local", "n_workers": 2, "wall_s": 9.0, "n_players": 3,
           "n_finished": 2, "players": players, "population": pop}
    write_json(tmp_path / "summary.json", doc, "study_summary")
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, "-m", "vpcalib", "report", "--study", str(tmp_path / "summary.json"),
                        "--out", str(tmp_path / "rep")], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    figs = sorted(p.name for p in (tmp_path / "rep" / "figures").glob("*.png"))
    assert len(figs) == 2 and "population" in figs[1], figs
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "Population" in html and "<th>finished</th><td>2</td>" in html
    assert (tmp_path / "rep" / "report.pdf").stat().st_size > 1000
    # --study is a report of its own (the table exists: the refusal is for combining them)
    (tmp_path / "t.json").write_text("{}")
    r = subprocess.run([sys.executable, "-m", "vpcalib", "report", "--study", str(tmp_path / "summary.json"),
                        "--table", str(tmp_path / "t.json"), "--out", str(tmp_path / "rep2")],
                       capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 2 and "--study makes a report of its own" in r.stderr


def test_stamp_matches_only_the_same_inputs_settings_and_outputs(tmp_path):
    # the skip rule on its own (no computation): a stamp holds for exactly what made the outputs
    from vpcalib.study.stages import _write_stamp, input_hashes, is_up_to_date, sha256_json

    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.png").write_bytes(b"1")
    (tmp_path / "cam.json").write_text("{}")
    d = tmp_path / "p"
    d.mkdir()
    (d / "measurements.json").write_text('{"x": 1}')
    ins = {"photos": str(tmp_path / "photos"), "camera": str(tmp_path / "cam.json")}
    h, st = input_hashes(ins), sha256_json({"sigma_px": 1.0})
    _write_stamp(d, "measure", h, st, 1.0)
    assert is_up_to_date(d, "measure", input_hashes(ins), st)
    assert not is_up_to_date(d, "measure", input_hashes(ins), sha256_json({"sigma_px": 2.0}))
    (tmp_path / "photos" / "b.png").write_bytes(b"2")          # a photo added to the folder
    assert not is_up_to_date(d, "measure", input_hashes(ins), st)
    (tmp_path / "photos" / "b.png").unlink()
    assert is_up_to_date(d, "measure", input_hashes(ins), st)
    (d / "measurements.json").write_text('{"x": 2}')            # an output edited by hand
    assert not is_up_to_date(d, "measure", input_hashes(ins), st)
    with pytest.raises(InputError, match="camera not found"):
        input_hashes({"camera": str(tmp_path / "nope.json")})


# ------------------------------------------------------------------ photo folders, a remote scheduler

PHOTO_CHORDS = ("C", "G")
PHOTO_STAGES = ["measure", "calibrate", "table"]
PHOTO_SETTINGS = {k: v for k, v in SETTINGS.items() if k != "sample"}


def test_photo_player_camera_optional_and_checked(tmp_path):
    # a photo folder needs no camera (as `vpcalib measure`); what belongs to photos is refused elsewhere
    from vpcalib.core.hand import DEFAULT_HAND_LENGTH_MM
    from vpcalib.measure.folder import LANDMARK_SOURCES, MeasureOptions
    from vpcalib.study.spec import DEFAULT_SETTINGS
    from vpcalib.study.spec import LANDMARK_SOURCES as STUDY_SOURCES

    # the spec's literals are the command's defaults
    assert STUDY_SOURCES == LANDMARK_SOURCES
    m, o = DEFAULT_SETTINGS["measure"], MeasureOptions()
    assert m["hand_length_mm"] == DEFAULT_HAND_LENGTH_MM == o.hand_length_mm
    assert (m["landmarks"], m["hand"], m["sigma_px"], m["chords"]) == (o.landmarks, o.hand, o.sigma_px, o.chords)
    r = subprocess.run([sys.executable, "-c", "import sys, vpcalib.study.spec; print('jax' in sys.modules)"],
                       capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=60)
    assert r.stdout.strip() == "False", r.stdout + r.stderr       # checking a study file loads no JAX
    (tmp_path / "ph").mkdir()
    (tmp_path / "m.json").write_text("{}")
    (tmp_path / "cam.json").write_text("{}")
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["measure", "calibrate"],
           "players": [{"name": "a", "photos": "ph"}]}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    st = load_study(tmp_path / "s.json")
    assert st.players[0].camera is None and st.player_stages(st.players[0]) == ("measure", "calibrate")
    for player, match, where in (({"name": "a", "measurements": "m.json", "camera": "cam.json"},
                                  "camera belong.*photo folder", "$.players[0].camera"),
                                 ({"name": "a", "photos": "ph", "neck_file": "cam.json"},
                                  "neck_file holds poses for a known camera", "$.players[0].neck_file")):
        (tmp_path / "s.json").write_text(json.dumps(dict(doc, players=[player])))
        with pytest.raises(InputError, match=match) as e:
            load_study(tmp_path / "s.json")
        assert e.value.field == where
    for bad, match in (({"landmarks": "marker"}, "unknown landmark source 'marker'"),
                       ({"hand": "both"}, "unknown hand 'both'"), ({"sigma_px": 0}, "sigma_px 0")):
        (tmp_path / "s.json").write_text(json.dumps(dict(doc, settings={"measure": bad})))
        with pytest.raises(InputError, match=match):
            load_study(tmp_path / "s.json")


def test_worker_plugin_sets_the_jax_environment(monkeypatch, tmp_path):
    # a worker started by someone else: the plugin sets the single-thread flags (keeping what is set)
    # and, with a shared cache folder, its sub-folder for this CPU type
    from vpcalib.study.cluster import SINGLE_THREAD_ENV, JaxWorkerSetup, cpu_type

    for k in SINGLE_THREAD_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.setenv("VPCALIB_JAX_CACHE", "/elsewhere")

    class W:
        name = "w"
        nthreads = 1

    JaxWorkerSetup(str(tmp_path)).setup(W())
    assert os.environ["XLA_FLAGS"] == SINGLE_THREAD_ENV["XLA_FLAGS"] and os.environ["OMP_NUM_THREADS"] == "3"
    assert os.environ["VPCALIB_JAX_CACHE"] == str(tmp_path / cpu_type())
    monkeypatch.setenv("VPCALIB_JAX_CACHE", "/elsewhere")
    JaxWorkerSetup(None).setup(W())
    assert os.environ["VPCALIB_JAX_CACHE"] == "/elsewhere"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_one_line_exit_2(tmp_path):
    study_path = _study_file(tmp_path / "in", n=1)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "vpcalib", "study", str(study_path), "--out", str(tmp_path / "o"),
                        "--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--quiet"],
                       capture_output=True, text=True, env=env, timeout=120)
    print(f"unreachable scheduler refused after {time.monotonic() - t0:.1f} s")
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.count("\n") == 1 and "no Dask scheduler answered at tcp://127.0.0.1:" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def _env_alone() -> dict:
    from vpcalib.study.cluster import worker_env

    return dict(os.environ, PYTHONPATH=str(ROOT), **worker_env())


def _render_photos(folder: Path) -> None:
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.player import default_player
    from vpcalib.photos.camera import Camera, write_camera
    from vpcalib.photos.synth import RenderSettings, default_camera, render_synthetic_set

    s = render_synthetic_set(default_player(), select(load_library("builtin"), PHOTO_CHORDS), folder / "photos",
                             seed=5, camera=default_camera((640, 480)), n_board_views=0,
                             settings=RenderSettings(views=("top", "side")))
    write_camera(folder / "camera.json", Camera.from_json(s.truth["camera"]))


def _assert_same_doc(a, b, where="$"):
    """Two JSON documents equal: numbers to 1e-12, everything else exactly; wall times
    (``timing``, ``*_ms``) and where the file lies (``photos_dir``: the photos from the file's
    folder) left out."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), where
        for k in a:
            if k not in ("timing", "photos_dir") and not k.endswith("_ms"):
                _assert_same_doc(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            _assert_same_doc(x, y, f"{where}[{k}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=0, abs=1e-12) or (a != a and b != b), where
    else:
        assert a == b, where


@pytest.fixture(scope="module")
def photo_study(tmp_path_factory):
    """A study of a photo folder (rendered by `vpcalib synth`'s renderer) beside 2 measurements.json
    players, run on a LocalCluster of 2 workers; and `vpcalib measure` run alone on the same folder."""
    from vpcalib.core.io import write_json
    from vpcalib.study.cluster import start_client
    from vpcalib.study.run import run_study

    base = tmp_path_factory.mktemp("photo_study")
    inp = base / "in"
    _render_photos(inp)
    players = [{"name": "ph", "photos": "photos", "camera": "camera.json"}]
    for k in range(2):
        write_json(inp / f"m{k}.json", _measurements(k), "measurements")
        players.append({"name": f"p{k}", "measurements": f"m{k}.json"})
    doc = {"format": "vpcalib.study", "version": 1, "stages": PHOTO_STAGES, "settings": PHOTO_SETTINGS,
           "players": players}
    (inp / "study.json").write_text(json.dumps(doc, indent=1))
    alone = base / "alone.json"
    r = subprocess.run([sys.executable, "-m", "vpcalib", "measure", str(inp / "photos"), "--camera",
                        str(inp / "camera.json"), "--out", str(alone), "--quiet"], capture_output=True, text=True,
                       env=_env_alone(), timeout=1800)
    assert r.returncode == 0, r.stdout + r.stderr
    out = base / "local"
    client, cluster = start_client("local", 2)
    try:
        res = run_study(load_study(inp / "study.json"), out, client)
    finally:
        client.close()
        cluster.close()
    return {"base": base, "in": inp, "out": out, "alone": alone, "res": res}


def _player_numbers(d: Path) -> dict:
    cal = read_json(d / "calibration.json", "calibration")
    table = read_json(d / "table.json", "pose_table")
    return {"theta": np.array(cal["theta"]["values"]), "cov": np.array(cal["covariance"]),
            "resid": np.array([r["a_pred"] for r in cal["residuals"]]),
            "table_a": np.array([e["a"] for e in table["positions"]])}


@pytest.mark.slow
def test_photo_player_equals_measure_alone_rerun_skips_changed_photo_reruns(photo_study, tmp_path):
    import shutil

    import cv2

    res = photo_study["res"]
    assert {r.status for r in res.results.values()} == {"ran"}, res.results
    assert len(res.results) == 3 + 2 * 2 and res.n_finished == 3
    ph = photo_study["out"] / "ph"
    _assert_same_doc(read_json(photo_study["alone"], None), read_json(ph / "measurements.json", "measurements"))
    for doc_path in (photo_study["alone"], ph / "measurements.json"):         # each finds the photos
        rel = read_json(doc_path, None)["photos_dir"]
        assert (doc_path.parent / rel).resolve() == (photo_study["in"] / "photos").resolve()

    # the same inputs elsewhere (hashes are of content): a rerun skips every stage, touches no file
    # (one after the other, in a process with the workers' flags: the compiled programs are cached)
    inp, out = tmp_path / "in", tmp_path / "out"
    shutil.copytree(photo_study["in"], inp)
    shutil.copytree(photo_study["out"], out)
    before = _mtimes(out)
    _serial_reference(inp / "study.json", out)
    assert set(_statuses(out).values()) == {"up-to-date"}
    assert _mtimes(out) == before

    # one photo changed (a few pixels): only that player's measure runs again
    name = sorted((inp / "photos").glob("*.png"))[0]
    img = cv2.imread(str(name))
    img[:8, :8] = 255 - img[:8, :8]
    cv2.imwrite(str(name), img)
    _serial_reference(inp / "study.json", out)
    st = _statuses(out)
    assert st[("ph", "measure")] == "ran", st
    assert all(v == "up-to-date" for (p, _), v in st.items() if p != "ph"), st
    after = _mtimes(out)
    assert after["ph/stamps/measure.json"] != before["ph/stamps/measure.json"]
    assert all(after[k] == before[k] for k in before if not k.startswith("ph/"))


def _statuses(out: Path) -> dict:
    s = read_json(out / "study_summary.json", "study_summary")
    return {(p["name"], st["name"]): st["status"] for p in s["players"] for st in p["stages"]}


def _start(args, env, log: Path):
    return subprocess.Popen([sys.executable, "-m", *args], env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


@pytest.mark.slow
def test_remote_scheduler_with_workers_started_elsewhere_equals_local_cluster(photo_study, tmp_path):
    # `dask scheduler` + 2 `dask worker`s on 127.0.0.1 as subprocesses: w0 with the study's worker
    # environment, w1 started by "someone else" (no single-thread flags: the client's plugin sets them)
    from distributed import Client

    from vpcalib.study.cluster import SINGLE_THREAD_ENV

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    plain = {k: v for k, v in os.environ.items() if k not in SINGLE_THREAD_ENV}
    plain["PYTHONPATH"] = str(ROOT)
    procs = []
    try:
        procs.append(_start(["distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
                             "--no-dashboard"], plain, tmp_path / "scheduler.log"))
        for k, env in enumerate((_env_alone(), plain)):
            procs.append(_start(["distributed.cli.dask_worker", addr, "--nthreads", "1", "--nworkers", "1",
                                 "--name", f"w{k}", "--no-dashboard", "--memory-limit", "0"], env,
                                tmp_path / f"worker{k}.log"))
        with Client(addr, timeout="60s") as c:
            c.wait_for_workers(2, timeout=120)
        out = tmp_path / "remote"
        r = subprocess.run([sys.executable, "-m", "vpcalib", "study", str(photo_study["in"] / "study.json"),
                            "--out", str(out), "--scheduler", addr, "--quiet"], capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=1800)
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"on 2 workers ({addr})" in r.stderr and "dask dashboard" in r.stderr, r.stderr
        s = read_json(out / "study_summary.json", "study_summary")
        assert s["n_finished"] == 3 and s["scheduler"] == addr
        _assert_same_doc(read_json(photo_study["out"] / "ph" / "measurements.json", None),
                         read_json(out / "ph" / "measurements.json", None))
        for name in ("ph", "p0", "p1"):
            _assert_same(_player_numbers(photo_study["out"] / name), _player_numbers(out / name), name)

        def settings():
            import jax

            return {"XLA_FLAGS": os.environ.get("XLA_FLAGS"), "jax": "jax" in sys.modules,
                    "cache": jax.config.jax_compilation_cache_dir}

        with Client(addr, timeout="60s") as c:
            got = c.run(settings)
        assert len(got) == 2
        for w in got.values():       # both workers ran tasks with the flags in force when JAX started
            # (vpcalib's own compile options, core.compile_options, are added to them)
            assert set(SINGLE_THREAD_ENV["XLA_FLAGS"].split()) <= set(w["XLA_FLAGS"].split()) and w["cache"], got
        pids = {st["pid"] for st in (json.loads(p.read_text()) for p in out.glob("*/stamps/*.json"))}
        print(f"stages ran in {len(pids)} worker processes")
    finally:
        for p in procs[::-1]:        # each in its own session: the nanny's worker process too
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs[::-1]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_serial_run_records_an_unexpected_error_and_goes_on(tmp_path, monkeypatch):
    # a stage that raises something else than bad data (here a KeyError): failed with its message in
    # the summary and stamps/<stage>.error.json, its later stages blocked, the next player still runs
    import vpcalib.study.run as run_mod
    from vpcalib.study.stages import StageResult

    (tmp_path / "m.json").write_text(json.dumps(EMPTY_MEASUREMENTS))
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["calibrate", "table"],
           "players": [{"name": "a", "measurements": "m.json"}, {"name": "b", "measurements": "m.json"}]}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    calls = []

    def fake(study, player, stage, out):
        calls.append((player.name, stage))
        if player.name == "a":
            raise KeyError("no such thing")
        return StageResult(player=player.name, stage=stage, status="ran")

    monkeypatch.setattr(run_mod, "run_stage", fake)
    res = run_mod.run_study_serial(load_study(tmp_path / "s.json"), tmp_path / "out")
    assert calls == [("a", "calibrate"), ("b", "calibrate"), ("b", "table")]
    s = read_json(tmp_path / "out" / "study_summary.json", "study_summary")
    assert [p["status"] for p in s["players"]] == ["failed", "finished"]
    assert [st["status"] for st in s["players"][0]["stages"]] == ["failed", "blocked"]
    assert "KeyError" in res.results[("a", "calibrate")].message
    err = json.loads((tmp_path / "out" / "a" / "stamps" / "calibrate.error.json").read_text())
    assert "no such thing" in err["error"] and "KeyError" in err["traceback"]


def test_workers_say_when_a_stage_starts(tmp_path, monkeypatch):
    # the progress display's "running": each stage's start reaches the client through the scheduler's
    # event log, once, for this study only (an in-process cluster, so the stand-in stage is seen)
    from distributed import Client, LocalCluster

    import vpcalib.study.run as run_mod
    from vpcalib.study.stages import StageResult

    (tmp_path / "m.json").write_text(json.dumps(EMPTY_MEASUREMENTS))
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["calibrate", "table"],
           "players": [{"name": "a", "measurements": "m.json"}, {"name": "b", "measurements": "m.json"}]}
    (tmp_path / "s.json").write_text(json.dumps(doc))

    def fake(study, player, stage, out):
        time.sleep(0.2)
        return StageResult(player=player.name, stage=stage, status="ran")

    monkeypatch.setattr(run_mod, "run_stage", fake)
    seen, serial = [], []
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        client.log_event(run_mod.STARTED_TOPIC, {"token": "another study", "player": "a", "stage": "table"})
        run_mod.run_study(load_study(tmp_path / "s.json"), tmp_path / "out", client,
                          on_start=lambda p, st: seen.append((p, st)))
    run_mod.run_study_serial(load_study(tmp_path / "s.json"), tmp_path / "out2",
                             on_start=lambda p, st: serial.append((p, st)))
    want = [("a", "calibrate"), ("a", "table"), ("b", "calibrate"), ("b", "table")]
    # events are asynchronous: every stage once, in any order across players
    assert sorted(seen) == want and serial == want


def test_dashboard_line_says_when_nothing_answers(monkeypatch):
    import socket
    import types

    from vpcalib.study.cluster import dashboard_line

    monkeypatch.setitem(sys.modules, "bokeh", types.ModuleType("bokeh"))
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        live = dashboard_line(types.SimpleNamespace(dashboard_link=f"http://127.0.0.1:{port}/status"))
    dead = dashboard_line(types.SimpleNamespace(dashboard_link=f"http://127.0.0.1:{port}/status"))
    assert live == f"dask dashboard: http://127.0.0.1:{port}/status"
    assert dead.startswith("dask dashboard: none answers at") and "--no-dashboard" in dead


REAL_PHOTOS = ("image102.jpg", "image105.jpg", "image108.jpg")


@pytest.mark.slow
def test_real_photos_without_camera_as_a_study_player(shared_dir, tmp_path):
    # 3 real guitar photos (web photos: no camera, no EXIF focal length), measured as a study player
    # without 'camera': intrinsics fitted per photo, as `vpcalib measure` without --camera
    src = shared_dir / "data" / "real" / "guitar-photos"
    photos = tmp_path / "in" / "real"
    photos.mkdir(parents=True)
    labels = json.loads((src / "labels.json").read_text())
    for name in REAL_PHOTOS:        # the photo and its marked frets/strings, read where they lie
        for f in src.glob(Path(name).stem + "*"):
            os.symlink(f, photos / f.name)
    (photos / "labels.json").write_text(json.dumps({k: labels[k] for k in REAL_PHOTOS}))
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["measure"],
           "players": [{"name": "real", "photos": "real"}]}
    (tmp_path / "in" / "study.json").write_text(json.dumps(doc))
    _serial_reference(tmp_path / "in" / "study.json", tmp_path / "out")
    st = read_json(tmp_path / "out" / "study_summary.json", "study_summary")["players"][0]["stages"][0]
    assert st["status"] == "ran", st
    m = read_json(tmp_path / "out" / "real" / "measurements.json", "measurements")
    assert [p["image"] for p in m["photos"]] == list(REAL_PHOTOS)
    ok = [p for p in m["photos"] if p["status"] != "failed"]
    assert ok, [p.get("message") for p in m["photos"]]
    # no camera given: none claimed, each photo says where its focal length came from
    assert m.get("camera") is None and all(p["intrinsics"] in ("exif", "fitted") for p in ok), m["photos"]
    s = read_json(tmp_path / "out" / "study_summary.json", "study_summary")
    assert s["n_finished"] == 1


def test_progress_table_updates_per_player_and_stage(tmp_path):
    import io

    from vpcalib.study.progress import ProgressTable
    from vpcalib.study.stages import StageResult

    (tmp_path / "m.json").write_text(json.dumps(EMPTY_MEASUREMENTS))
    (tmp_path / "ph").mkdir()
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["measure", "calibrate", "table"],
           "players": [{"name": "a", "measurements": "m.json"}, {"name": "b", "photos": "ph"}]}
    (tmp_path / "s.json").write_text(json.dumps(doc))
    buf = io.StringIO()
    t = ProgressTable(load_study(tmp_path / "s.json"), stream=buf)
    assert t.lines() == ["a: calibrate:waiting  table:waiting",
                         "b: measure:waiting  calibrate:waiting  table:waiting"]
    t.started("b", "measure")
    assert t.lines()[1] == "b: measure:running  calibrate:waiting  table:waiting"
    t.update(StageResult(player="b", stage="measure", status="ran"))
    t.started("b", "measure")           # a late start event does not hide the result
    t.update(StageResult(player="a", stage="calibrate", status="failed"))
    t.update(StageResult(player="a", stage="table", status="blocked"))
    assert t.lines() == ["a: calibrate:FAILED  table:blocked", "b: measure:done  calibrate:waiting  table:waiting"]
    t.close()
    drawn = buf.getvalue()
    assert "measure:done" in drawn and "calibrate:FAILED" in drawn and "2/2" in drawn and "1/3" in drawn
