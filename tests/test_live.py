"""vpcalib live: the retargetable Hermite motion, OSC in -> VMC out, MIDI, bad input, the viewer.

Timing assertions use the timestamps the bridge itself records (``t_s`` in
each frame, its stats), never this test's wall clock, so a loaded machine
slows them down without failing them.
"""
import logging
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from vpcalib.live.bridge import Bridge, BridgeConfig
from vpcalib.live.midi import ChordRecognizer, LoopbackPort, open_input, table_chord_sets
from vpcalib.live.schedule import LiveMotion, UnknownChord
from vpcalib.live.vmc import bone_quaternions, parse_bundle
from vpcalib.motion.animate import transition
from vpcalib.motion.rig import BONES

FPS = 60.0
ARTIFACTS = Path(__file__).resolve().parent.parent / "out" / "test_artifacts"


@pytest.fixture(scope="module")
def table():
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table

    return build_table(select(load_library("builtin"), ["C", "G", "Am"]), paper())


def _qangle_deg(q1, q2):
    """Angle (deg) between rotations given as quaternions (x, y, z, w), (..., 4).

    From the relative rotation's vector part (scipy), not from the dot
    product, whose arccos turns float32 rounding into ~0.03° of noise.
    """
    from scipy.spatial.transform import Rotation

    q1, q2 = np.broadcast_arrays(np.asarray(q1, dtype=float), np.asarray(q2, dtype=float))
    r = Rotation.from_quat(q1.reshape(-1, 4)).inv() * Rotation.from_quat(q2.reshape(-1, 4))
    return np.degrees(r.magnitude()).reshape(q1.shape[:-1])


class Receiver:
    """A VMC receiver on 127.0.0.1: collects every bundle in a thread."""

    def __init__(self):
        import threading

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.frames = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                d = self.sock.recv(65536)
            except socket.timeout:
                continue
            self.frames.append(parse_bundle(d))

    def wait_for(self, pred, timeout_s=60.0):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if pred(self.frames):
                return True
            time.sleep(0.02)
        return False

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def _bridge(table, rx, **kw):
    cfg = dict(fps=FPS, vmc_port=rx.port, osc_port=0, ws_port=None, start_chord="C")
    cfg.update(kw)
    return Bridge(table, BridgeConfig(**cfg)).start()


def _angle_to(frame, expect):
    return max(float(_qangle_deg(frame["quats"][b], expect[k])) for k, b in enumerate(BONES))


# ------------------------------------------------------------------------- scheduler (no sockets)

def test_change_from_rest_is_the_animators_change(table):
    m = LiveMotion(table, "C", min_change_s=1 / FPS)
    seg = m.change_to("G", 10.0, 10.25)
    (a0, p0), (a1, p1) = m.shape("C"), m.shape("G")
    tr = transition(a0, a1, p0, p1, m.params, m.motion)
    np.testing.assert_allclose(seg.coef_a, np.asarray(tr.coef_a), atol=1e-12)
    assert not seg.retargeted
    s = m.state(10.25)
    np.testing.assert_allclose(s.a, a1, atol=1e-12)
    assert not s.changing and s.chord == "G"
    np.testing.assert_allclose(m.state(10.0).a, a0, atol=1e-12)
    with pytest.raises(UnknownChord):
        m.change_to("Bb13", 11.0)


def test_change_mid_transition_is_continuous_in_position_and_velocity(table):
    m = LiveMotion(table, "C", min_change_s=1 / FPS)
    m.change_to("G", 0.0, 0.25)
    t_switch = 0.1
    before = m.state(t_switch)
    seg = m.change_to("Am", t_switch, t_switch + 0.25)
    after = m.state(t_switch)
    assert seg.retargeted
    np.testing.assert_allclose(after.a, before.a, atol=1e-12)
    np.testing.assert_allclose(after.a_dot, before.a_dot, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(after.palm_dot, before.palm_dot, rtol=1e-9, atol=1e-9)
    # frame steps across the switch (between two frames) are no larger than the steps around it
    ts = np.arange(0, 0.36, 1 / FPS)
    k = 6
    t_mid = 0.5 * (ts[k - 1] + ts[k])
    m2 = LiveMotion(table, "C", min_change_s=1 / FPS)
    m2.change_to("G", 0.0, 0.25)
    a, switched = [], False
    for t in ts:
        if not switched and t >= t_mid:
            m2.change_to("Am", t_mid, t_mid + 0.25)
            switched = True
        a.append(m2.state(t).a)
    step = np.abs(np.diff(np.stack(a), axis=0)).max(axis=(1, 2))
    normal = max(step[k - 4:k - 1].max(), step[k:k + 3].max())
    assert step[k - 1] <= 1.25 * normal, (step[k - 4:k + 3], normal)
    # the hand arrives at Am; restarting from a table pose (C or G) would have jumped
    np.testing.assert_allclose(m2.state(t_mid + 0.25).a, m2.shape("Am")[0], atol=1e-12)
    mid = np.stack(a)[k - 1]
    jump = min(np.abs(m2.shape(c)[0] - mid).max() for c in ("C", "G"))
    assert jump > 1.25 * normal, (jump, normal)  # the criterion above would catch that


def test_midi_recognizer_held_notes(table):
    import mido

    r = ChordRecognizer(table_chord_sets(table))
    out = []
    for notes in ([48, 52, 55, 60, 64], [43, 47, 50, 55, 59, 67]):
        for n in notes:
            out.append(r.feed(mido.Message("note_on", note=n, velocity=90)))
        for n in notes:
            out.append(r.feed(mido.Message("note_off", note=n)))
    assert [c for c, _ in out if c] == ["C", "G"]
    assert all(p is None for _, p in out)
    bad = [r.feed(mido.Message("note_on", note=n, velocity=90)) for n in (60, 62, 64)]
    assert bad[-1][0] is None and "match no chord" in bad[-1][1]


def test_vmc_encoder_is_byte_identical_to_python_osc(table):
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    from vpcalib.live.vmc import VmcEncoder, bone_offsets_m

    m = LiveMotion(table, "C")
    off = bone_offsets_m(m.hand)
    enc = VmcEncoder(off)
    rng = np.random.default_rng(1)
    for k in range(3):
        q = rng.normal(size=(len(BONES), 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        got = enc.encode(q, seq=k, t_s=0.5 + k, chord="Am", u=0.25, kind="tick")
        b = OscBundleBuilder(IMMEDIATELY)

        def msg(addr, *args):
            mb = OscMessageBuilder(addr)
            for v in args:
                mb.add_arg(*v) if isinstance(v, tuple) else mb.add_arg(v)
            return mb.build()

        b.add_content(msg("/VMC/Ext/OK", 1))
        b.add_content(msg("/VMC/Ext/T", 0.5 + k))
        b.add_content(msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
        for j, name in enumerate(BONES):
            b.add_content(msg("/VMC/Ext/Bone/Pos", name, *map(float, off[j]), *map(float, q[j])))
        b.add_content(msg("/vpcalib/frame", k, (0.5 + k, "d"), "Am", 0.25, "tick"))
        assert got == b.build().dgram
        back = parse_bundle(got)
        assert back["seq"] == k and back["chord"] == "Am" and set(back["quats"]) == set(BONES)
        np.testing.assert_allclose(back["quats"]["LeftIndexDistal"], q[BONES.index("LeftIndexDistal")], atol=1e-6)


# ------------------------------------------------------------------------------ the bridge

def test_osc_time_tag_to_vmc_reaches_the_chord_on_time(table):
    from pythonosc.osc_bundle_builder import OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    rx = Receiver()
    b = _bridge(table, rx)
    try:
        assert rx.wait_for(lambda f: len(f) > 10)
        m = OscMessageBuilder("/vpcalib/chord")
        m.add_arg("G")
        bb = OscBundleBuilder(time.time() + 0.2)
        bb.add_content(m.build())
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(bb.build().dgram, ("127.0.0.1", b.osc_port))
        tx.close()
        assert rx.wait_for(lambda f: any(x["chord"] == "G" for x in f))
        t_rx, chord, arrive_s, _ = b.events[0]
        assert rx.wait_for(lambda f: f[-1]["t_s"] > arrive_s + 0.3)
    finally:
        stats = b.stop()
        rx.close()
    assert chord == "G"
    # the time tag, mapped onto the bridge clock: 0.2 s after sending, so at most 0.2 s after receipt
    assert 0.1 < arrive_s - t_rx <= 0.2 + 0.005, arrive_s - t_rx
    expect = bone_quaternions(*b.motion.shape("G"), b.hand)
    frames = sorted(rx.frames, key=lambda f: f["seq"])
    period = 1 / FPS
    near = [f for f in frames if abs(f["t_s"] - arrive_s) <= period]
    assert near and min(_angle_to(f, expect) for f in near) <= 1.0
    after = [f for f in frames if f["t_s"] >= arrive_s + period]
    assert after and max(_angle_to(f, expect) for f in after) <= 1.0
    before = [f for f in frames if t_rx - 0.1 < f["t_s"] < t_rx]
    assert before and min(_angle_to(f, expect) for f in before) > 5.0  # C is not G: the check can fail
    # the stream keeps its rate (bridge timestamps of tick frames)
    ticks = np.array([f["t_s"] for f in frames if f["kind"] == "tick"])
    dt = np.diff(ticks)
    assert abs(np.median(dt) - period) < 0.1 * period, np.median(dt)
    # ticks skipped by a starved clock thread (load on a shared machine), not sent late in bursts
    assert stats["missed_ticks"] <= 0.2 * stats["tick_frames"], stats
    assert [f["seq"] for f in frames] == list(range(frames[0]["seq"], frames[0]["seq"] + len(frames)))
    assert stats["latency_ms"]["n"] == 1 and stats["event_frames"] == 1


def test_change_mid_transition_has_no_jump_in_the_vmc_stream(table):
    rx = Receiver()
    b = _bridge(table, rx, osc_port=None)
    try:
        assert rx.wait_for(lambda f: len(f) > 10)
        b.submit("G", b.now_s() + 0.4)
        t_g = b.events[-1][0]
        assert rx.wait_for(lambda f: f[-1]["t_s"] > t_g + 0.15)
        b.submit("Am", b.now_s() + 0.4)  # mid-transition
        t_am, _, arrive_am, _ = b.events[-1]
        assert rx.wait_for(lambda f: f[-1]["t_s"] > arrive_am + 0.1)
    finally:
        b.stop()
        rx.close()
    assert b.motion.segment.retargeted
    frames = sorted(rx.frames, key=lambda f: f["seq"])
    t = np.array([f["t_s"] for f in frames])
    q = np.array([[f["quats"][n] for n in BONES] for f in frames])   # (n, 16, 4)
    step = _qangle_deg(q[1:], q[:-1])                                 # (n - 1, 16) degrees per step
    rate = step / np.diff(t)[:, None]                                 # degrees per second
    k = int(np.flatnonzero((t >= t_am) & np.array([f["kind"] == "event" for f in frames]))[0])
    window = (t[1:] > t_g + 0.02) & (t[1:] < arrive_am) & (np.abs(np.arange(1, len(t)) - k) > 1)
    normal = rate[window].max(axis=0)                                 # per bone, over the change
    for j in (k - 1, k):  # the steps into and out of the event frame
        assert (rate[j] <= 1.25 * normal + 1.0).all(), (BONES, rate[j], normal)
    # a restart from G's table pose would have jumped: that step is far above normal
    g = bone_quaternions(*b.motion.shape("G"), b.hand)
    jump_rate = _qangle_deg(q[k - 1], g) / (t[k] - t[k - 1])
    assert (jump_rate > 1.25 * normal + 1.0).any()


def test_midi_notes_of_c_then_g_give_c_g_and_following_poses(table, record_property):
    import mido

    rx = Receiver()
    b = _bridge(table, rx, start_chord="Am", osc_port=None)
    name = f"vpcalib-test-{time.monotonic_ns()}"
    try:
        try:
            port = open_input(name, b.midi_message)
            out = mido.open_output(name)
            which = "rtmidi virtual port (ALSA sequencer)"
        except OSError:
            port = LoopbackPort(name)
            out = port
            which = "in-memory loopback (no ALSA sequencer on this machine)"
        b.attach_midi(port)
        record_property("midi_port", which)
        print(f"MIDI test ran on: {which}")
        for k, notes in enumerate(([48, 52, 55, 60, 64], [43, 47, 50, 55, 59, 67])):
            for n in notes:
                out.send(mido.Message("note_on", note=n, velocity=90))
            assert rx.wait_for(lambda f: len(b.events) == k + 1 and f[-1]["t_s"] > b.events[-1][2] + 0.05)
            for n in notes:
                out.send(mido.Message("note_off", note=n))
        if out is not port:
            out.close()
    finally:
        b.stop()
        rx.close()
    assert [e[1] for e in b.events] == ["C", "G"]
    assert all(e[3] == "midi" for e in b.events)
    frames = sorted(rx.frames, key=lambda f: f["seq"])
    for k, (_, chord, arrive_s, _) in enumerate(b.events):
        expect = bone_quaternions(*b.motion.shape(chord), b.hand)
        end = b.events[k + 1][0] if k + 1 < len(b.events) else np.inf
        held = [f for f in frames if arrive_s + 1 / FPS <= f["t_s"] < end]
        assert held and max(_angle_to(f, expect) for f in held) <= 1.0
        assert all(f["chord"] == chord for f in held)


def test_bad_input_is_logged_and_the_stream_keeps_running(table, caplog):
    import mido
    from pythonosc.osc_message_builder import OscMessageBuilder

    caplog.set_level(logging.INFO, logger="vpcalib.live")
    rx = Receiver()
    b = _bridge(table, rx, ws_port=0)
    b2 = None
    try:
        assert rx.wait_for(lambda f: len(f) > 5)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        m = OscMessageBuilder("/vpcalib/chord")
        m.add_arg("Xmaj13")
        tx.sendto(m.build().dgram, ("127.0.0.1", b.osc_port))     # unknown chord
        tx.sendto(b"#bundle\x00\x01", ("127.0.0.1", b.osc_port))   # malformed OSC
        tx.sendto(b"\x00\xff garbage", ("127.0.0.1", b.osc_port))  # not OSC at all
        m = OscMessageBuilder("/vpcalib/chord")
        m.add_arg(3)
        tx.sendto(m.build().dgram, ("127.0.0.1", b.osc_port))     # wrong argument type
        for when in (float("nan"), 1e9):                          # a time no change can keep
            m = OscMessageBuilder("/vpcalib/chord")
            m.add_arg("G")
            m.add_arg(when)
            tx.sendto(m.build().dgram, ("127.0.0.1", b.osc_port))
        port = LoopbackPort()
        b.attach_midi(port)
        for n in (60, 62, 64):                                    # C D E: no chord
            port.send(mido.Message("note_on", note=n, velocity=80))
        # ports already in use: a second bridge on the same OSC and WebSocket ports
        rx2 = Receiver()
        b2 = _bridge(table, rx2, osc_port=b.osc_port, ws_port=b.ws.port)
        assert b2.osc_port is None and b2.ws is None
        seq_now = rx.frames[-1]["seq"]
        assert rx.wait_for(lambda f: b.problems >= 7 and max(x["seq"] for x in f) > seq_now + 20)
        assert rx2.wait_for(lambda f: len(f) > 20)  # the second bridge streams too
        tx.close()
    finally:
        if b2 is not None:
            b2.stop()
            rx2.close()
        b.stop()
        rx.close()
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "unknown chord 'Xmaj13'" in text
    assert text.count("malformed packet") >= 2
    assert "wants a chord name" in text
    assert "match no chord" in text
    assert "cannot listen" in text and "running without OSC input" in text
    assert "running without the WebSocket feed" in text
    assert text.count("asked to arrive") == 2
    assert b.events == [] and b.problems == 7
    assert all(f["chord"] == "C" for f in rx.frames)


def test_cli_live_runs_and_writes_stats(table, tmp_path, capsys):
    from vpcalib.cli.main import main
    from vpcalib.core.io import read_json, write_json

    tp = tmp_path / "table.json"
    write_json(tp, table, "pose_table")
    st = tmp_path / "stats.json"
    rc = main(["live", "--table", str(tp), "--osc-port", "0", "--ws-port", "-1", "--vmc", "127.0.0.1:9",
               "--duration", "1", "--stats", str(st)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "frame-interval jitter" in out
    doc = read_json(st, "live_stats")
    assert doc["tick_frames"] > 10
    assert main(["live", "--table", str(tp), "--start", "Nope"]) == 2


def test_verbose_logs_every_event(table, caplog):
    """--verbose sets the bridge's logger to DEBUG: each accepted event gets a line (it only
    turned the root logger to INFO, which showed JAX's backend lines and no event)."""
    rx = Receiver()
    b = _bridge(table, rx, ws_port=0)
    caplog.set_level(logging.DEBUG, logger="vpcalib.live")
    try:
        assert b.submit("G", source="api")
    finally:
        b.stop()
        rx.close()
    assert any("'G', in place in" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------- the viewer

def test_view_server_serves_its_folder_and_the_frames_only(tmp_path):
    import http.client
    import json

    from vpcalib.live.web import WebServer

    frames = tmp_path / "frames.json"
    frames.write_text(json.dumps({"frames": []}))
    srv = WebServer("127.0.0.1", 0, config={"frames": "/frames.json"}, frames_path=frames).start()
    try:
        def get(path):
            c = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
            c.request("GET", path)
            r = c.getresponse()
            body = r.read()
            c.close()
            return r.status, body

        assert get("/")[0] == 200 and b"viewer.js" in get("/")[1]
        assert get("/static/viewer.js")[0] == 200
        status, lic = get("/static/vendor/three/LICENSE")
        assert status == 200 and b"MIT" in lic
        assert json.loads(get("/config.json")[1]) == {"frames": "/frames.json"}
        assert json.loads(get("/frames.json")[1]) == {"frames": []}
        for bad in ("/static/../web.py", "/static/%2e%2e/web.py", "/../../etc/passwd", "/static/", "/web.py"):
            assert get(bad)[0] == 404, bad
        # a second server on the same port is refused with OSError (the CLI turns it into one line)
        with pytest.raises(OSError):
            WebServer("127.0.0.1", srv.port).start()
    finally:
        srv.close()
    from vpcalib.cli.main import main

    assert main(["view"]) == 2
    assert main(["view", str(frames), "--live", "127.0.0.1:8765"]) == 2
    assert main(["view", "--live", "nohost"]) == 2


def _chrome():
    import tempfile

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for f in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--no-first-run", "--use-gl=angle",
              "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=800,600",
              f"--user-data-dir={tempfile.mkdtemp(prefix='vpcalib-chrome-')}"):
        opts.add_argument(f)
    opts.binary_location = "/usr/bin/chromium"
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)


@pytest.mark.slow
def test_viewer_in_headless_chromium_follows_the_live_feed(table):
    import io
    import shutil

    from PIL import Image

    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        pytest.fail("chromium and chromedriver are needed: apt-get install -y chromium chromium-driver")
    rx = Receiver()
    b = _bridge(table, rx, ws_port=0, osc_port=None)
    d = None
    try:
        d = _chrome()
        d.get(f"http://127.0.0.1:{b.ws.port}/")

        def viewer():
            return d.execute_script("return window.vpcalibViewer ? {r: window.vpcalibViewer.rendered, "
                                    "n: window.vpcalibViewer.received, c: window.vpcalibViewer.chord, "
                                    "ok: window.vpcalibViewer.connected} : null")

        def wait(pred, timeout_s=90):
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                v = viewer()
                if v and pred(v):
                    return v
                time.sleep(0.2)
            raise AssertionError(f"viewer state {viewer()}")

        wait(lambda v: v["ok"] and v["n"] > 10 and v["c"] == "C" and v["r"] > 5)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        shot_c = d.get_screenshot_as_png()
        b.submit("G", b.now_s() + 0.2)
        n0 = viewer()["n"]
        wait(lambda v: v["c"] == "G" and v["n"] > n0 + 30)
        time.sleep(0.5)
        shot_g = d.get_screenshot_as_png()
    finally:
        if d is not None:
            d.quit()
        b.stop()
        rx.close()
    (ARTIFACTS / "viewer_C.png").write_bytes(shot_c)
    (ARTIFACTS / "viewer_G.png").write_bytes(shot_g)
    img_c = np.asarray(Image.open(io.BytesIO(shot_c)).convert("RGB"), dtype=float)
    img_g = np.asarray(Image.open(io.BytesIO(shot_g)).convert("RGB"), dtype=float)
    assert img_c.shape == img_g.shape
    bar = int(img_c.shape[0] * 0.85)  # above the control bar (its time label changes anyway)
    changed = (np.abs(img_c[80:bar] - img_g[80:bar]).max(axis=2) > 30).mean()
    assert changed > 0.002, changed  # the hand moved on the canvas
    assert img_c[80:bar].std() > 5  # and something was drawn at all
