"""The live bridge: chord events in (OSC, MIDI), hand poses out (VMC over OSC, WebSocket).

Threads (all daemons, stopped by :meth:`Bridge.stop`):

* the **frame clock** sends a frame every 1/fps s on a fixed grid
  (``tick`` frames); a tick that is more than one period late is skipped
  and counted, never sent in a burst;
* the **OSC listener** (UDP, 127.0.0.1) reads ``/vpcalib/chord "Am"``
  (optional float argument: seconds from now; or a bundle time tag: the
  absolute time the chord must be in place) and answers a valid event at
  once with an ``event`` frame from the new segment, so the latency
  event -> first frame does not wait for the next tick;
* MIDI arrives through a port's callback (:mod:`vpcalib.live.midi`);
* the WebSocket feed runs in :class:`vpcalib.live.web.WebServer`'s thread.

Motion is :class:`vpcalib.live.schedule.LiveMotion` under one lock. Bad
input (unknown chord, malformed OSC, MIDI notes matching no chord) and a
port already in use are logged (logger ``vpcalib.live``) and the stream
goes on. Times: ``t_s`` is seconds since the bridge started
(``time.perf_counter``); OSC time tags (NTP, wall clock) are mapped onto it
through ``time.time()`` read at receipt.
"""
from __future__ import annotations

import json
import logging
import math
import socket
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from vpcalib.core.neck import NeckGeometry
from vpcalib.live.midi import ChordRecognizer, open_input, table_chord_sets
from vpcalib.live.schedule import LiveMotion, UnknownChord
from vpcalib.live.vmc import VMC_PORT, VmcEncoder, bone_offsets_m, bone_quaternions
from vpcalib.live.web import WebServer
from vpcalib.motion.animate import MotionParams
from vpcalib.motion.rig import chain_landmarks, local_rotations, palm_matrices

log = logging.getLogger("vpcalib.live")
#: Default OSC input port of the bridge.
OSC_PORT = 39540
#: Default WebSocket / viewer port.
WS_PORT = 8765
#: An event asked to arrive further ahead than this (s), or at a time that is not a number
#: (NaN, inf), is refused with a log line: a NaN time killed the clock and input threads, a
#: 1e9 s one froze the hand mid-change.
MAX_AHEAD_S = 60.0


@dataclass(frozen=True)
class BridgeConfig:
    """Where the bridge listens and sends (ports: None = off, 0 = any free port).

    Attributes
    ----------
    fps : float
        Frame rate of the output stream, Hz.
    vmc_host, vmc_port : str, int
        Where VMC bundles go (UDP).
    osc_host, osc_port : str, int or None
        Where chord events are read (UDP).
    ws_host, ws_port : str, int or None
        The WebSocket feed and the viewer page.
    midi_port : str or None
        Name of a virtual MIDI input port to open.
    start_chord : str or None
        The chord held at the start.
    """

    fps: float = 60.0
    vmc_host: str = "127.0.0.1"
    vmc_port: int = VMC_PORT
    osc_host: str = "127.0.0.1"
    osc_port: int | None = OSC_PORT
    ws_host: str = "127.0.0.1"
    ws_port: int | None = WS_PORT
    midi_port: str | None = None
    start_chord: str | None = None

    def __post_init__(self):
        if not (math.isfinite(self.fps) and 1.0 <= self.fps <= 1000.0):
            raise ValueError(f"fps must be in [1, 1000], got {self.fps!r}")


def _summary_ms(x) -> dict:
    x = np.asarray(x, dtype=float) * 1e3
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


class Bridge:
    """The live system. ``Bridge(table, config).start()``; :meth:`stop` returns the stats.

    Parameters
    ----------
    table : dict
        A pose table.
    config : BridgeConfig
    chord_sets : dict or None
        MIDI note-to-chord map (:func:`vpcalib.live.midi.load_midi_map`); default: the table's chords.
    motion : MotionParams or None
    """

    def __init__(self, table: dict, config: BridgeConfig = BridgeConfig(), chord_sets: dict | None = None,
                 motion: MotionParams | None = None):
        self.config = config
        self.motion = LiveMotion(table, config.start_chord, motion, min_change_s=1.0 / config.fps)
        self.hand = self.motion.hand
        self.neck = NeckGeometry.from_json(table["neck"]) if "neck" in table else NeckGeometry()
        self.encoder = VmcEncoder(bone_offsets_m(self.hand))
        self.recognizer = ChordRecognizer(table_chord_sets(table) if chord_sets is None else chord_sets)
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.seq = 0
        self.t_origin = time.perf_counter()
        self.vmc_addr = (config.vmc_host, int(config.vmc_port))
        self.tick_sent_s: deque = deque(maxlen=1_000_000)
        self.tick_late_s: deque = deque(maxlen=1_000_000)
        self.latency_s: list = []
        self.events: list = []  # (t_received_s, chord, arrive_s, source)
        self.problems = 0
        self.missed_ticks = 0
        self.event_frames = 0
        self.osc_port: int | None = None
        self.ws: WebServer | None = None
        self.midi = None
        self._threads: list = []
        self._osc_sock = None
        self._out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def now_s(self) -> float:
        return time.perf_counter() - self.t_origin

    # -- output -----------------------------------------------------------------------------------
    def _emit(self, kind: str) -> float:
        """Send the frame of now (caller holds the lock); returns the send time, s."""
        t = self.now_s()
        st = self.motion.state(t)
        rot = local_rotations(st.a, self.hand)
        quats = bone_quaternions(st.a, st.palm, self.hand, rot=rot)
        dgram = self.encoder.encode(quats, seq=self.seq, t_s=t, chord=st.chord, u=st.u, kind=kind)
        try:
            self._out.sendto(dgram, self.vmc_addr)
        except OSError as e:  # e.g. no route; the clock goes on
            log.warning("VMC send to %s:%d failed: %s", *self.vmc_addr, e)
        t_sent = self.now_s()
        if self.ws is not None and self.ws.clients:
            lm = st.palm[:3] + chain_landmarks(rot, self.hand) @ palm_matrices(st.palm).T
            self.ws.broadcast(json.dumps({"type": "frame", "seq": self.seq, "t": round(t, 6), "chord": st.chord,
                                          "u": round(st.u, 4), "kind": kind,
                                          "landmarks_mm": np.round(lm, 2).tolist()}))
        self.seq += 1
        return t_sent

    def _clock(self) -> None:
        period = 1.0 / self.config.fps
        start = self.now_s() + period
        k = 0
        while not self.stop_event.is_set():
            due = start + k * period
            wait = due - self.now_s()
            if wait > 0 and self.stop_event.wait(wait):
                break
            with self.lock:
                late = self.now_s() - due
                t_sent = self._emit("tick")
            self.tick_sent_s.append(t_sent)
            self.tick_late_s.append(late)
            k += 1
            behind = int((self.now_s() - (start + k * period)) / period)
            if behind >= 1:  # skip, do not burst
                self.missed_ticks += behind
                k += behind

    # -- input ------------------------------------------------------------------------------------
    def submit(self, chord: str, arrive_s: float | None = None, source: str = "api",
               t_received_s: float | None = None) -> bool:
        """Change to ``chord``, in place at ``arrive_s`` (bridge seconds; None: default change time).

        Sends an event frame at once. Unknown chords are logged and ignored (returns False).
        """
        t_rx = self.now_s() if t_received_s is None else t_received_s
        if arrive_s is not None and not (math.isfinite(arrive_s) and arrive_s - t_rx <= MAX_AHEAD_S):
            self.problems += 1
            log.warning("%s: %r asked to arrive %s s from now; ignored (give a time within %g s)", source, chord,
                        arrive_s - t_rx, MAX_AHEAD_S)
            return False
        with self.lock:
            try:
                seg = self.motion.change_to(chord, self.now_s(), arrive_s)
            except UnknownChord:
                self.problems += 1
                have = ", ".join(list(self.motion.shapes)[:12])
                log.warning("%s: unknown chord %r (not in the pose table; have %s); ignored", source, chord, have)
                return False
            t_sent = self._emit("event")
            self.event_frames += 1
        self.latency_s.append(t_sent - t_rx)
        self.events.append((t_rx, chord, seg.end_s, source))
        log.debug("%s: %r, in place in %.0f ms", source, chord, 1e3 * (seg.end_s - t_rx))
        if arrive_s is not None and seg.end_s > arrive_s + 1e-9:
            log.info("%s: %r requested %.1f ms ahead; arrives after the shortest change (%.1f ms)", source, chord,
                     1e3 * (arrive_s - t_rx), 1e3 * seg.duration_s)
        return True

    def osc_datagram(self, dgram: bytes, t_received_s: float | None = None) -> None:
        """Handle one OSC packet (message or bundle); malformed packets are logged."""
        from pythonosc.osc_bundle import OscBundle
        from pythonosc.osc_message import OscMessage
        from pythonosc.parsing.osc_types import IMMEDIATELY

        t_rx = self.now_s() if t_received_s is None else t_received_s
        wall = time.time()
        try:
            if OscBundle.dgram_is_bundle(dgram):
                items, stack = [], [OscBundle(dgram)]
                while stack:
                    b = stack.pop()
                    for c in b:
                        if isinstance(c, OscBundle):
                            stack.append(c)
                        else:
                            items.append((None if b.timestamp == IMMEDIATELY else b.timestamp, c))
            elif OscMessage.dgram_is_message(dgram):
                items = [(None, OscMessage(dgram))]
            else:
                raise ValueError("neither an OSC message nor a bundle")
        except Exception as e:  # pythonosc's ParseError, struct errors, decoding errors
            self.problems += 1
            log.warning("osc: malformed packet (%d bytes) ignored: %s", len(dgram), e)
            return
        for tag, m in items:
            if m.address != "/vpcalib/chord":
                self.problems += 1
                log.warning("osc: unknown address %r ignored (expected /vpcalib/chord)", m.address)
                continue
            p = list(m.params)
            if not p or not isinstance(p[0], str) or (len(p) > 1 and not isinstance(p[1], (int, float))):
                self.problems += 1
                log.warning("osc: /vpcalib/chord wants a chord name [and seconds from now], got %r; ignored", p)
                continue
            arrive = None
            if tag is not None:
                arrive = t_rx + (tag - wall)
            elif len(p) > 1:
                arrive = t_rx + float(p[1])
            self.submit(p[0], arrive, source="osc", t_received_s=t_rx)

    def midi_message(self, msg) -> None:
        """Handle one mido message (the MIDI port's callback)."""
        t_rx = self.now_s()
        try:
            chord, problem = self.recognizer.feed(msg)
        except Exception as e:
            self.problems += 1
            log.warning("midi: message %r ignored: %s", msg, e)
            return
        if problem:
            self.problems += 1
            log.warning("midi: %s; ignored", problem)
        if chord is not None:
            self.submit(chord, None, source="midi", t_received_s=t_rx)

    def attach_midi(self, port) -> None:
        """Read chord events from a port with a ``callback`` attribute (e.g. :class:`~vpcalib.live.midi.LoopbackPort`)."""
        port.callback = self.midi_message
        self.midi = port

    def _osc_loop(self, sock) -> None:
        while not self.stop_event.is_set():
            try:
                dgram, _ = sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                break
            self.osc_datagram(dgram, self.now_s())

    # -- life cycle -------------------------------------------------------------------------------
    def start(self) -> "Bridge":
        c = self.config
        self.motion.warm_up()
        with self.lock:  # compile/warm the frame path too
            self.motion.state(0.0)
            self._emit("tick")
        if c.osc_port is not None:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind((c.osc_host, int(c.osc_port)))
                s.settimeout(0.2)
                self._osc_sock = s
                self.osc_port = s.getsockname()[1]
                th = threading.Thread(target=self._osc_loop, args=(s,), name="vpcalib-osc", daemon=True)
                th.start()
                self._threads.append(th)
                log.info("osc: listening on %s:%d", c.osc_host, self.osc_port)
            except OSError as e:
                s.close()
                log.error("osc: cannot listen on %s:%s (%s); running without OSC input", c.osc_host, c.osc_port, e)
        if c.ws_port is not None:
            hello = {"type": "hello", "fps": c.fps, "neck": self.neck.to_json(), "chords": list(self.motion.shapes)}
            try:
                self.ws = WebServer(c.ws_host, c.ws_port, config={"ws": "/ws", "neck": self.neck.to_json()},
                                    hello=hello).start()
                log.info("viewer: http://%s:%d/", c.ws_host, self.ws.port)
            except OSError as e:
                self.ws = None
                log.error("viewer: %s; running without the WebSocket feed", e)
        if c.midi_port is not None:
            try:
                self.midi = open_input(c.midi_port, self.midi_message)
                log.info("midi: virtual input port %r", c.midi_port)
            except OSError as e:
                log.error("midi: %s; running without MIDI input", e)
        th = threading.Thread(target=self._clock, name="vpcalib-clock", daemon=True)
        th.start()
        self._threads.append(th)
        return self

    def stop(self) -> dict:
        self.stop_event.set()
        for th in self._threads:
            th.join(5)
        if self._osc_sock is not None:
            self._osc_sock.close()
        if self.ws is not None:
            self.ws.close()
        if self.midi is not None:
            try:
                self.midi.close()
            except Exception:
                pass
        self._out.close()
        return self.stats()

    def stats(self) -> dict:
        """Latency and frame-clock numbers, measured by the bridge (data_schema/live_stats.schema.json)."""
        sent = np.asarray(self.tick_sent_s)
        dev = np.abs(np.diff(sent) - 1.0 / self.config.fps) if sent.size > 1 else np.zeros(0)
        return {"format": "vpcalib.live_stats", "version": 1, "fps": self.config.fps,
                "config": asdict(self.config), "duration_s": float(self.now_s()),
                "tick_frames": int(sent.size), "event_frames": int(self.event_frames),
                "missed_ticks": int(self.missed_ticks), "events": len(self.events), "problems": int(self.problems),
                "latency_ms": _summary_ms(self.latency_s),
                "frame_interval_jitter_ms": _summary_ms(dev),
                "tick_lateness_ms": _summary_ms(np.asarray(self.tick_late_s))}


def format_stats(st: dict) -> str:
    """Two readable lines of :meth:`Bridge.stats`."""
    lat, jit = st["latency_ms"], st["frame_interval_jitter_ms"]
    a = (f"{st['events']} events, latency event -> first frame: median {lat['median']:.2f} ms, "
         f"p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms") if lat["n"] else f"{st['events']} events"
    b = (f"{st['tick_frames']} frames at {st['fps']:g} Hz ({st['missed_ticks']} ticks skipped); "
         f"frame-interval jitter median {jit['median']:.2f} ms, p99 {jit['p99']:.2f} ms, max {jit['max']:.2f} ms"
         if jit["n"] else f"{st['tick_frames']} frames")
    return a + "\n" + b + f"\n{st['problems']} bad inputs logged"


__all__ = ["OSC_PORT", "WS_PORT", "BridgeConfig", "Bridge", "format_stats"]
