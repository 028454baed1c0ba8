"""``vpcalib view``: the 3D viewer in the browser, for a frames file or a running ``vpcalib live``."""
from __future__ import annotations

from vpcalib.cli.args import finite_float, input_file, int_range
from vpcalib.cli.serving import wait_until_stopped
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.live.web import WebServer


def add_parser(sub):
    p = sub.add_parser(
        "view", help="3D viewer (three.js) of a frames file in the browser, on 127.0.0.1",
        description="Serve the viewer page on 127.0.0.1 for a frames file (vpcalib animate --frames-out) or "
                    "for a running vpcalib live (--live): hand and fretboard in 3D, play/pause/scrub, chord name. "
                    "(vpcalib live also serves the same page itself.)")
    p.add_argument("frames", nargs="?", default=None, type=input_file(), help="frames JSON (vpcalib animate --frames-out)")
    p.add_argument("--live", default=None, metavar="HOST:PORT",
                   help="show the WebSocket feed of a vpcalib live at HOST:PORT (e.g. 127.0.0.1:8765) instead")
    p.add_argument("--table", default=None, type=input_file(), help="pose table for the neck geometry (default: the standard neck)")
    p.add_argument("--port", type=int_range(0, 65535), default=8766, help="port on 127.0.0.1 (default 8766; 0: any free port)")
    p.add_argument("--duration", type=finite_float(0, 86400), default=None, help="stop after this many seconds (default: Ctrl-C)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:

    if (args.frames is None) == (args.live is None):
        raise InputError("give a frames file or --live HOST:PORT (one of them)", field="frames",
                         fix="vpcalib view frames.json, or vpcalib view --live 127.0.0.1:8765")
    if args.frames is not None:
        read_json(args.frames, "frames")  # validate before serving
        config = {"frames": "/frames.json"}
    else:
        host, _, port = args.live.rpartition(":")
        if not host or not port.isdigit():
            raise InputError(f"cannot read {args.live!r}", field="--live", fix="write HOST:PORT, e.g. 127.0.0.1:8765")
        config = {"ws": f"ws://{host}:{int(port)}/ws"}
    neck = NeckGeometry()
    if args.table:
        table = read_json(args.table, "pose_table")
        neck = NeckGeometry.from_json(table["neck"]) if "neck" in table else neck
    try:
        srv = WebServer("127.0.0.1", args.port, config={**config, "neck": neck.to_json()},
                        frames_path=args.frames).start()
    except OSError as e:
        raise InputError(str(e), field="--port", fix="pick another port, or 0 for any free one") from None
    print(f"viewer: http://127.0.0.1:{srv.port}/  (Ctrl-C stops)", flush=True)
    wait_until_stopped(args.duration)
    srv.close()
    return 0
