"""``vpcalib export``: an animation (frames file) as glTF 2.0 (.glb) or BVH."""
from __future__ import annotations

from pathlib import Path

from vpcalib.cli.args import input_file, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry
from vpcalib.export.bvh import write_bvh
from vpcalib.export.frames import load_frames
from vpcalib.export.gltf import write_glb
from vpcalib.motion.animate import load_table


def add_parser(sub):
    p = sub.add_parser(
        "export", help="export frames as a skinned glTF 2.0 (.glb) or BVH for Blender, Unity ...",
        description="Write the animation of a frames file (vpcalib animate --frames-out) as a binary glTF 2.0 "
                    "(joints, skinned mesh, one rotation per joint per frame) or as BVH; bone names and the rest "
                    "pose are in docs/live.md.")
    p.add_argument("frames", type=input_file(), help="frames JSON (vpcalib animate --frames-out)")
    p.add_argument("--out", required=True, type=output_file((".glb", ".bvh")), help="hand.glb or hand.bvh")
    p.add_argument("--table", default=None, type=input_file(),
                   help="pose table to take the hand from (only for frames files written without one)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import time

    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in (".glb", ".bvh"):
        raise InputError(f"cannot write {out.name!r}", field="--out", fix="name it .glb (glTF 2.0) or .bvh")
    hand = None if args.table is None else HandGeometry.from_json(load_table(args.table)["hand"])
    t0 = time.perf_counter()
    fd = load_frames(args.frames, hand)
    (write_glb if ext == ".glb" else write_bvh)(fd, out)
    print(f"wrote {out} ({fd.n} frames at {fd.fps:g} fps, 16 joints, {time.perf_counter() - t0:.2f} s)")
    return 0
