"""``vpcalib board``: printable ChArUco board and neck-marker strips at true scale."""
from __future__ import annotations

from vpcalib.cli.args import checked, finite_float, output_dir
from vpcalib.photos.board import parse_board, write_printables


def add_parser(sub):
    p = sub.add_parser("board", help="write the printable ChArUco board and neck-marker strips",
                       description="Write the ChArUco board and the two neck-marker strips at true scale "
                                   "(PDF pages of the printed size, or PNGs carrying their DPI), with "
                                   "board.json and neck_markers.json describing them.")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder")
    p.add_argument("--board", default="default", type=checked(parse_board, "board spec"),
                   help="'default', a board JSON, or inline 'SXxSY:SQUARE_MM:MARKER_MM:DICT[:legacy]'")
    p.add_argument("--format", default="pdf", choices=("pdf", "png"))
    p.add_argument("--dpi", type=finite_float(50, 2400), default=300.0, help="print resolution (default 300)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    files = write_printables(args.out, args.board, dpi=args.dpi, fmt=args.format)
    for f in files:
        print(f"wrote {f}")
    return 0
