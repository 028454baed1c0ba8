"""Benchmark (not a test): study throughput, LocalCluster vs the same players one after the other.

Makes N synthetic players (measurements of :func:`vpcalib.core.player.random_player`
on the given chords), writes a study file (calibrate -> sample -> table), then,
in the same run:

* **serial**: every player one after the other in one process
  (:func:`vpcalib.study.run.run_study_serial`, the workers' environment: one
  thread), after a warm-up player that compiles;
* **cluster**: the same players on a LocalCluster of W single-threaded workers
  (:func:`vpcalib.study.run.run_study`), after a warm-up round (one player per
  worker) that loads the compiled programs into each worker.

With ``--photo-players M``, a second comparison in the same run: M players
given as photo folders (rendered like ``vpcalib synth``: the chords from two
views, 640x480), measure -> calibrate -> table (no sampler: it would make
the bench long, and its cost is the first comparison's), serial vs
LocalCluster the same way.

Prints players per hour of each, the measured per-player cost (CPU-seconds
of a worker per player, per stage) and from it the estimate of what 1000
players need on a cluster of C cores. Both use the persistent compile cache; on a shared
machine the numbers move with the load (``uptime`` is printed). Usage::

    .venv/bin/python scripts/bench_study.py --players 8 --workers 2 --steps 200
    .venv/bin/python scripts/bench_study.py --players 4 --chords C,G --steps 12 --walkers 8 --max-iter 4 \\
        --sharing small            # the tests' tiny players (their compiled programs are cached)
    .venv/bin/python scripts/bench_study.py --players 0 --photo-players 4 --chords C,G --max-iter 4 \\
        --sharing small            # photo-folder players only
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


#: --sharing small: the few-parameter layout of the tests (vpcalib.posterior.synthetic.SMALL_SHARING)
SMALL = {"a0": "fixed", "alpha": "hand", "beta": "hand", "gamma": "fixed", "eta": "fixed", "palm_kappa": "hand",
         "palm_offset": "fixed"}


def make_study(folder: Path, n: int, chords: list, steps: int, walkers: int, first: int = 0, *,
               max_iter: int = 30, sharing: str = "default") -> Path:
    import vpcalib.calibration as cal
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.io import write_json
    from vpcalib.core.player import random_player

    folder.mkdir(parents=True, exist_ok=True)
    lib = select(load_library("builtin"), chords)
    players = []
    for k in range(first, first + n):
        write_json(folder / f"m{k}.json", cal.synthetic_measurements(random_player(100 + k), lib, 1.5, k),
                   "measurements")
        players.append({"name": f"p{k:04d}", "measurements": f"m{k}.json"})
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["calibrate", "sample", "table"],
           "settings": {"calibrate": {"max_iter": max_iter,
                                      "config": {"sharing": SMALL} if sharing == "small" else {}},
                        "sample": {"steps": steps, "walkers": walkers, "warmup": 0, "move": "mixed",
                                   "check_every": max(6, steps // 2), "summary_draws": 8},
                        "table": {"select": chords, "draws": 4}},
           "players": players}
    (folder / "study.json").write_text(json.dumps(doc, indent=1))
    return folder / "study.json"


def make_photo_study(folder: Path, n: int, chords: list, first: int = 0, *, max_iter: int = 30,
                     sharing: str = "default", size=(640, 480)) -> Path:
    """n photo-folder players (measure -> calibrate -> table), each random_player(200 + k) rendered."""
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.player import random_player
    from vpcalib.photos.camera import Camera, write_camera
    from vpcalib.photos.synth import RenderSettings, default_camera, render_synthetic_set

    folder.mkdir(parents=True, exist_ok=True)
    lib = select(load_library("builtin"), chords)
    players = []
    for k in range(first, first + n):
        d = folder / f"ph{k}"
        s = render_synthetic_set(random_player(200 + k), lib, d / "photos", seed=k, camera=default_camera(size),
                                 n_board_views=0, settings=RenderSettings(views=("top", "side")))
        write_camera(d / "camera.json", Camera.from_json(s.truth["camera"]))
        players.append({"name": f"ph{k:04d}", "photos": f"ph{k}/photos", "camera": f"ph{k}/camera.json"})
    doc = {"format": "vpcalib.study", "version": 1, "stages": ["measure", "calibrate", "table"],
           "settings": {"calibrate": {"max_iter": max_iter,
                                      "config": {"sharing": SMALL} if sharing == "small" else {}},
                        "table": {"select": chords, "draws": 4}},
           "players": players}
    (folder / "study.json").write_text(json.dumps(doc, indent=1))
    return folder / "study.json"


def serial(study: Path, warm: Path, out: Path) -> float:
    """Wall seconds of the serial run (in a fresh process with the workers' environment)."""
    from vpcalib.study.cluster import worker_env

    code = ("import sys, time; from vpcalib.study.spec import load_study; from vpcalib.study.run import "
            "run_study_serial as r; r(load_study(sys.argv[1]), sys.argv[3]); t = time.perf_counter(); "
            "res = r(load_study(sys.argv[2]), sys.argv[4]); dt = time.perf_counter() - t; "
            "print([k for k, v in res.results.items() if v.status not in ('ran', 'up-to-date')]); print(dt)")
    env = dict(os.environ, PYTHONPATH=str(ROOT), **worker_env())
    p = subprocess.run([sys.executable, "-c", code, str(warm), str(study), str(out / "warm"), str(out / "run")],
                       check=True, env=env, capture_output=True, text=True)
    failed, dt = p.stdout.strip().splitlines()[-2:]
    if failed != "[]":
        print(f"  not finished (serial): {failed}", flush=True)
    return float(dt)


def cluster(study: Path, warm: Path, out: Path, workers: int) -> tuple[float, dict]:
    """(wall seconds, stage -> summed seconds) of the LocalCluster run."""
    from vpcalib.study.cluster import start_client
    from vpcalib.study.run import run_study
    from vpcalib.study.spec import load_study

    client, cl = start_client("local", workers)
    try:
        run_study(load_study(warm), out / "warm", client)
        t = time.perf_counter()
        res = run_study(load_study(study), out / "run", client)
        wall = time.perf_counter() - t
    finally:
        client.close()
        cl.close()
    busy = {}
    for (_, stage), r in res.results.items():
        busy[stage] = busy.get(stage, 0.0) + r.seconds
    failed = [k for k, r in res.results.items() if r.status not in ("ran", "up-to-date")]
    if failed:
        print(f"  not finished: {failed}", flush=True)
    return wall, busy


def compare(label: str, study: Path, warm: Path, out: Path, n: int, workers: int) -> float:
    """Serial vs LocalCluster on the same players; print players/hour; return worker seconds a player."""
    t_ser = serial(study, warm, out / "serial")
    print(f"[{label}] serial, one process: {n} players in {t_ser:.1f} s = "
          f"{3600 * n / t_ser:.1f} players/hour ({t_ser / n:.1f} s per player)", flush=True)
    t_cl, busy = cluster(study, warm, out / "cluster", workers)
    total = sum(busy.values())
    per_stage = ", ".join(f"{k} {v / n:.1f} s" for k, v in busy.items())
    print(f"[{label}] LocalCluster, {workers} workers: {n} players in {t_cl:.1f} s = "
          f"{3600 * n / t_cl:.1f} players/hour; speed-up {t_ser / t_cl:.2f}x; "
          f"worker busy {total:.1f} s ({total / n:.1f} s per player: {per_stage})", flush=True)
    return total / n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--players", type=int, default=8, help="measurements.json players (0: none)")
    ap.add_argument("--photo-players", type=int, default=0, help="photo-folder players (0: none)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chords", default="C,G,D,Am,Em,E")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--walkers", type=int, default=16)
    ap.add_argument("--max-iter", type=int, default=30, help="outer calibration iterations")
    ap.add_argument("--sharing", choices=["default", "small"], default="default",
                    help="calibration layout: the default config, or the tests' few-parameter one")
    ap.add_argument("--cluster-cores", type=int, default=256, help="cores of the cluster of the estimate")
    args = ap.parse_args(argv)
    chords = args.chords.split(",")
    per_player = {}
    with tempfile.TemporaryDirectory(prefix="bench_study_") as tmp:
        tmp = Path(tmp)
        kw = dict(max_iter=args.max_iter, sharing=args.sharing)
        print(f"load average before: {os.getloadavg()}", flush=True)
        if args.players:
            study = make_study(tmp / "in", args.players, chords, args.steps, args.walkers, **kw)
            warm = make_study(tmp / "warm", args.workers, chords, args.steps, args.walkers, first=args.players,
                              **kw)
            per_player["measurements"] = compare("measurements.json players, calibrate-sample-table", study, warm,
                                                 tmp / "m", args.players, args.workers)
        if args.photo_players:
            t = time.perf_counter()
            study = make_photo_study(tmp / "pin", args.photo_players, chords, **kw)
            warm = make_photo_study(tmp / "pwarm", args.workers, chords, first=args.photo_players, **kw)
            print(f"rendered {args.photo_players + args.workers} photo folders in {time.perf_counter() - t:.0f} s",
                  flush=True)
            per_player["photos"] = compare("photo-folder players, measure-calibrate-table", study, warm, tmp / "p",
                                           args.photo_players, args.workers)
        print(f"load average after: {os.getloadavg()}")
        for what, cost in per_player.items():
            core_h = 1000 * cost / 3600
            print(f"estimate, 1000 {what} players: {core_h:.1f} core-hours of stages; on {args.cluster_cores} "
                  f"cores {core_h / args.cluster_cores * 60:.1f} min + one compile per worker (from the shared "
                  f"cache: seconds; cold: minutes)")

if __name__ == "__main__":
    main()
