"""Benchmark of the live bridge and the exporters (numbers printed, nothing asserted).

    python scripts/bench_live.py [--table table.json] [--events 200] [--fps 60]

* event -> first frame latency and frame-clock jitter, as the bridge measures
  them (its ``--stats``; ``vpcalib live`` runs in its own process), for OSC
  events sent over UDP on 127.0.0.1 every 50-150 ms
  (about half of them arriving mid-transition); targets of issue 22:
  latency <= 5 ms median and <= 10 ms p99, jitter <= 2 ms at 60 Hz;
* export of a 1-minute animation (60 fps, 3600 frames) to .glb and .bvh
  (target <= 2 s), reading the frames file included.
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from vpcalib.core.io import read_json, write_json  # noqa: E402
from vpcalib.live.bridge import format_stats  # noqa: E402


def _table(path):
    if path:
        return read_json(path, "pose_table")
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table

    return build_table(select(load_library("builtin"), ["C", "G", "Am", "D"]), paper())


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def bench_bridge(table_path: str, chords: list, n_events: int, fps: float) -> dict:
    """``vpcalib live`` in its own process (as in use); this process sends OSC and drains VMC."""
    import json
    import subprocess

    from pythonosc.osc_message_builder import OscMessageBuilder

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    stop = threading.Event()
    got = [0]

    def drain():
        while not stop.is_set():
            try:
                rx.recv(65536)
                got[0] += 1
            except socket.timeout:
                pass

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    osc_port = _free_udp_port()
    duration = 3.0 + n_events * 0.1 + 2.0
    with tempfile.TemporaryDirectory() as d:
        stats = os.path.join(d, "stats.json")
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
        proc = subprocess.Popen([sys.executable, "-m", "vpcalib", "live", "--table", table_path, "--fps", str(fps),
                                 "--osc-port", str(osc_port), "--ws-port", "-1",
                                 "--vmc", f"127.0.0.1:{rx.getsockname()[1]}", "--duration", str(duration),
                                 "--stats", stats], stdout=subprocess.PIPE, text=True, env=env)
        line = proc.stdout.readline()  # "streaming ..." once it runs
        if "streaming" not in line:
            raise RuntimeError(f"vpcalib live did not start: {line!r}")
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rng = np.random.default_rng(0)
        time.sleep(1.0)
        for k in range(n_events):
            m = OscMessageBuilder("/vpcalib/chord")
            m.add_arg(chords[k % len(chords)])
            m.add_arg(float(rng.uniform(0.1, 0.3)))
            tx.sendto(m.build().dgram, ("127.0.0.1", osc_port))
            time.sleep(float(rng.uniform(0.05, 0.15)))
        proc.communicate(timeout=duration + 120)
        st = json.loads(Path(stats).read_text())
    stop.set()
    th.join(2)
    st["received_frames"] = got[0]
    return st


def bench_export(table) -> dict:
    from vpcalib.export.bvh import write_bvh
    from vpcalib.export.frames import load_frames
    from vpcalib.export.gltf import write_glb
    from vpcalib.motion.animate import animate_progression, frames_to_json, paper_motion, parse_progression

    chords = [e["id"] for e in table["positions"] if e.get("status") != "invalid"]
    prog = parse_progression(" ".join(f"{chords[k % len(chords)]}:1" for k in range(60)))
    frames, poses, _ = animate_progression(table, prog, 60.0)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        fj = os.path.join(d, "frames.json")
        write_json(fj, frames_to_json(frames, prog, 60.0, paper_motion(), "bench", hand=poses.hand), "frames")
        t0 = time.perf_counter()
        fd = load_frames(fj)
        out["read_frames_s"] = time.perf_counter() - t0
        for ext, fn in ((".glb", write_glb), (".bvh", write_bvh)):
            fn(fd, os.path.join(d, "warm" + ext))  # imports (scipy, pygltflib) once
            t0 = time.perf_counter()
            fn(load_frames(fj), os.path.join(d, "hand" + ext))
            out[f"export{ext}_s"] = time.perf_counter() - t0
            out[f"size{ext}_bytes"] = os.path.getsize(os.path.join(d, "hand" + ext))
        out["n_frames"] = fd.n
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", default=None)
    ap.add_argument("--events", type=int, default=200)
    ap.add_argument("--fps", type=float, default=60.0)
    a = ap.parse_args(argv)
    table = _table(a.table)
    chords = [e["id"] for e in table["positions"] if e.get("status") != "invalid"]
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as d:
        tp = os.path.join(d, "table.json")
        write_json(tp, table, "pose_table")
        st = bench_bridge(tp, chords, a.events, a.fps)
    print(format_stats(st))
    print(f"tick lateness vs grid: median {st['tick_lateness_ms']['median']:.2f} ms, "
          f"p99 {st['tick_lateness_ms']['p99']:.2f} ms; frames received {st['received_frames']}")
    ex = bench_export(table)
    print(f"export of {ex['n_frames']} frames (1 min at 60 fps), reading frames.json included: "
          f".glb {ex['export.glb_s']:.2f} s ({ex['size.glb_bytes'] / 1e6:.1f} MB), "
          f".bvh {ex['export.bvh_s']:.2f} s ({ex['size.bvh_bytes'] / 1e6:.1f} MB); "
          f"reading frames.json alone {ex['read_frames_s']:.2f} s")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
