"""``vpcalib annotate``: mark and correct landmarks, neck points and chord labels in the browser."""
from __future__ import annotations

from vpcalib.annotate.fit import LiveFit
from vpcalib.annotate.server import HOST, make_app, make_server
from vpcalib.annotate.session import (
    Session,
    annotations_source,
    detection_source,
    marker_set_source,
    markers_source,
)
from vpcalib.cli.args import finite_float, input_dir, input_file, int_range
from vpcalib.core.errors import InputError
from vpcalib.photos.camera import read_camera
from vpcalib.photos.detector import detect_fretting_hand


def add_parser(sub):
    p = sub.add_parser("annotate", help="mark and correct landmarks, neck points and chord labels in the browser",
                       description="Starts a local web page (127.0.0.1 only) showing each photo in DIR with its 21 "
                                   "landmarks (from DIR/annotations.json, else a marked hand, else the learned hand "
                                   "detector, else any coloured markers), the hand "
                                   "model fitted live, neck points and the chord label. Save writes "
                                   "DIR/annotations.json, DIR/labels.csv and DIR/neck_points.json (previous "
                                   "versions kept as .bak), which `vpcalib measure DIR` reads.")
    p.add_argument("dir", metavar="DIR", type=input_dir(), help="folder of chord photos")
    p.add_argument("--camera", default=None, type=input_file(), help="camera.json from `vpcalib camera` (else a guessed camera)")
    p.add_argument("--chords", default="builtin", type=input_file(presets=("builtin",)), help="'builtin' or the chord library the labels refer to")
    p.add_argument("--port", type=int_range(0, 65535), default=8765, help="port on 127.0.0.1 (0: any free port)")
    p.add_argument("--sigma-px", type=finite_float(0, 100, lo_open=True), default=2.0, help="landmark noise the live fit assumes, px")
    p.add_argument("--no-detector", action="store_true",
                   help="pre-fill only from annotations and markers, not from the learned hand detector")
    p.set_defaults(run=run)
    return p


def prefill_sources(detector: bool = True) -> tuple:
    """Pre-fill sources of the page, best first: the saved annotations, a marked
    hand, the learned hand detector (real photos), any markers at all."""
    found = (detection_source(detect_fretting_hand, "detector:mediapipe"),) if detector else ()
    return (annotations_source, marker_set_source, *found, markers_source)


def run(args) -> int:
    import sys

    if not 0 <= args.port <= 65535:
        raise InputError("must be 0..65535", field="--port")
    camera = read_camera(args.camera) if args.camera else None
    session = Session(args.dir, sources=prefill_sources(detector=not args.no_detector))
    live = LiveFit(session, camera, args.chords, sigma_px=args.sigma_px)
    print("compiling the fit (first run only)…", file=sys.stderr, flush=True)
    t = live.warm_up()
    print(f"  ready in {t:.1f} s", file=sys.stderr, flush=True)
    server = make_server(make_app(session, live), args.port)
    # the URL once the socket is bound (port 0: the one the system gave)
    config_started = server.startup

    async def startup(sockets=None):
        await config_started(sockets=sockets)
        port = server.servers[0].sockets[0].getsockname()[1] if server.servers else args.port
        print(f"vpcalib annotate: open http://{HOST}:{port}/ in your browser (Ctrl+C stops)", flush=True)
    server.startup = startup
    server.run()
    return 0
