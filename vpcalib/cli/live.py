"""``vpcalib live``: the real-time bridge (chord events in, hand poses out)."""
from __future__ import annotations

from vpcalib.cli.args import finite_float, input_file, int_range, output_file
from vpcalib.cli.serving import wait_until_stopped
from vpcalib.core.errors import InputError
from vpcalib.core.io import write_json
from vpcalib.live.bridge import OSC_PORT, WS_PORT, Bridge, BridgeConfig, format_stats
from vpcalib.live.midi import load_midi_map
from vpcalib.live.vmc import VMC_PORT
from vpcalib.motion.animate import load_table


def add_parser(sub):
    p = sub.add_parser(
        "live", help="real-time bridge: OSC/MIDI chord events in, VMC poses and a WebSocket feed out",
        description="Listen for chord events (OSC /vpcalib/chord \"Am\" with an optional time tag; MIDI notes on "
                    "a virtual port) and move the hand with the paper's Hermite motion, arriving on time; "
                    "stream poses at a fixed rate as VMC OSC bundles and over a WebSocket for vpcalib's viewer "
                    "(docs/live.md). Ctrl-C stops and prints the latency and frame-clock stats.")
    p.add_argument("--table", required=True, type=input_file(), help="pose table JSON (vpcalib table)")
    p.add_argument("--fps", type=finite_float(1, 240), default=60.0, help="output frame rate, Hz (default 60)")
    p.add_argument("--start", default=None, help="chord held at the start (default: the table's first)")
    p.add_argument("--osc-port", type=int_range(-1, 65535), default=OSC_PORT, help=f"OSC input port on 127.0.0.1 (default {OSC_PORT}; "
                   "-1: off)")
    p.add_argument("--vmc", default=f"127.0.0.1:{VMC_PORT}", help=f"VMC receiver HOST:PORT (default 127.0.0.1:{VMC_PORT})")
    p.add_argument("--ws-port", type=int_range(-1, 65535), default=WS_PORT, help=f"viewer and WebSocket port on 127.0.0.1 (default "
                   f"{WS_PORT}; -1: off)")
    p.add_argument("--midi", default=None, help="open a virtual MIDI input port with this name (needs ALSA)")
    p.add_argument("--midi-map", default=None, type=input_file(), help="note-to-chord map JSON (data_schema/midi_map.schema.json)")
    p.add_argument("--duration", type=finite_float(0, 86400), default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.add_argument("--stats", default=None, type=output_file(), help="write the stats JSON here on exit")
    p.add_argument("--verbose", action="store_true", help="log every event")
    p.set_defaults(run=run)
    return p


def _hostport(text: str):
    host, _, port = text.rpartition(":")
    try:
        port_n = int(port)
    except ValueError:
        port_n = -1
    if not host or not 0 < port_n < 65536:
        raise InputError(f"cannot read {text!r}", field="--vmc", fix="write HOST:PORT, e.g. 127.0.0.1:39539")
    return host, port_n


def run(args) -> int:
    import logging

    # the root logger stays at WARNING (JAX's INFO lines about absent TPU backends say nothing
    # here); the bridge's own logger: INFO, and every event with --verbose
    logging.basicConfig(level=logging.WARNING, format="vpcalib live: %(message)s")
    logging.getLogger("vpcalib.live").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    host, port = _hostport(args.vmc)
    table = load_table(args.table)
    chord_sets = None if args.midi_map is None else load_midi_map(args.midi_map)
    try:
        cfg = BridgeConfig(fps=args.fps, vmc_host=host, vmc_port=port,
                           osc_port=None if args.osc_port < 0 else args.osc_port,
                           ws_port=None if args.ws_port < 0 else args.ws_port,
                           midi_port=args.midi, start_chord=args.start)
    except ValueError as e:
        raise InputError(str(e), field="--fps") from None
    if args.start is not None and not any(e["id"] == args.start for e in table["positions"]):
        raise InputError(f"chord {args.start!r} is not in the pose table", path=str(args.table), field="--start")
    bridge = Bridge(table, cfg, chord_sets=chord_sets)
    bridge.start()
    print(f"streaming VMC to {host}:{port} at {args.fps:g} Hz"
          + (f"; OSC in on 127.0.0.1:{bridge.osc_port}" if bridge.osc_port else "")
          + (f"; viewer http://127.0.0.1:{bridge.ws.port}/" if bridge.ws else "") + "; Ctrl-C stops", flush=True)
    wait_until_stopped(args.duration)
    stats = bridge.stop()
    print(format_stats(stats))
    if args.stats:
        write_json(args.stats, stats, "live_stats")
        print(f"wrote {args.stats}")
    return 0
