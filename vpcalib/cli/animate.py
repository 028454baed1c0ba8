"""``vpcalib animate``: a chord progression as frames and a preview video."""
from __future__ import annotations

import math

from vpcalib.cli.args import checked, finite_float, input_file, output_dir, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.hand import hand_length_of
from vpcalib.core.io import read_json, write_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.motion.animate import (
    MotionParams,
    animate_progression,
    frames_to_json,
    load_progression,
    load_table,
    paper_motion,
)
from vpcalib.motion.plots import save_animation
from vpcalib.photos.render_cv import renderer_for, write_video
from vpcalib.voicing.plan import progression_from_plan

#: Highest frame rate accepted, frames per second (a preview; beyond it only allocations grow).
MAX_FPS = 240.0


def add_parser(sub):
    p = sub.add_parser(
        "animate", help="animate a chord progression from a pose table (Hermite motion, paper eqs. 4-6)",
        description="Generate the hand's motion for a chord progression from a pose table (paper "
                    "eqs. 4-6, corrected Hermite basis) and write a preview video; optionally the frames "
                    "as JSON (data_schema/frames.schema.json).")
    p.add_argument("--table", required=True, type=input_file(), help="pose table JSON (vpcalib table)")
    p.add_argument("--progression", default=None,
                   help="'C:1 G:1 Am:1 F:2' (NAME:SECONDS[:CHANGE_SECONDS]) or a progression JSON file "
                        "(optional with --plan: then it only sets the timing)")
    p.add_argument("--plan", default=None, type=input_file(),
                   help="voicing plan JSON (vpcalib voicing): play its chosen position of each chord")
    p.add_argument("--fps", type=finite_float(1, MAX_FPS), default=30.0,
                   help=f"frames per second (default 30; 1..{MAX_FPS:g})")
    p.add_argument("--out", default="video.mp4", type=output_file(),
                   help="preview video: .mp4 (opencv or matplotlib) or .gif (matplotlib)")
    p.add_argument("--frames-out", default=None, type=output_file(), help="write the frames as JSON here")
    p.add_argument("--png-dir", default=None, type=output_dir(), help="opencv backend: also write each frame as PNG here")
    p.add_argument("--backend", choices=("opencv", "matplotlib"), default="opencv")
    p.add_argument("--size", default="640x480", type=checked(_size, "size"), help="opencv frame size WIDTHxHEIGHT (default 640x480)")
    p.add_argument("--view", default=None, type=checked(_view, "view"),
                   help="opencv viewing direction 'X,Y,Z' in the neck frame (default -0.1,0.3,1)")
    for name, dflt in (("phi0", 0.02), ("phi1", 0.0), ("psi0", 3.0), ("psi1", 0.0)):
        p.add_argument(f"--{name}", type=finite_float(0, 1e6), default=None,
                       help=f"velocity weight {name} of paper eqs. 5-6 (paper preset {dflt:g})")
    p.add_argument("--no-video", action="store_true", help="only compute (and write --frames-out)")
    p.set_defaults(run=run)
    return p


def _size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"cannot read {text!r}", field="--size", fix="write WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise InputError(f"{text!r} is out of range", field="--size", fix="16..8192 pixels each")
    return w, h


def _view(text):
    if text is None:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v) or sum(x * x for x in v) == 0:
        raise InputError(f"cannot read {text!r}", field="--view",
                         fix="write three finite numbers X,Y,Z, not all 0")
    return v


def run(args) -> int:
    import time
    from pathlib import Path

    import numpy as np

    out = Path(args.out)
    if not args.no_video:
        ext = out.suffix.lower()
        if ext not in (".mp4", ".gif") or (ext == ".gif" and args.backend == "opencv"):
            raise InputError(f"cannot write {out.name!r} with the {args.backend} backend", field="--out",
                             fix="use .mp4 (opencv, matplotlib) or .gif (matplotlib)")
    if args.png_dir and args.backend != "opencv":
        raise InputError("PNG frames come from the opencv backend", field="--png-dir",
                         fix="drop --png-dir or use --backend opencv")
    size = _size(args.size) if isinstance(args.size, str) else args.size
    view = args.view
    table = load_table(args.table)
    if args.plan is None and args.progression is None:
        raise InputError("no chords to play", field="--progression",
                         fix="give --progression 'C:1 G:1', or --plan plan.json from vpcalib voicing")
    progression = None if args.progression is None else load_progression(args.progression)
    if args.plan is not None:
        progression = progression_from_plan(read_json(args.plan, "voicing_plan"), progression,
                                            path=str(args.plan))
    base = paper_motion().to_json()
    base.update({k: getattr(args, k) for k in base if getattr(args, k) is not None})
    motion = MotionParams.from_json(base, path="<command line>")
    t0 = time.perf_counter()
    frames, poses, _ = animate_progression(table, progression, args.fps, motion, table_path=str(args.table))
    n = int(frames.t_s.shape[0])
    print(f"{n} frames ({progression.duration_s:g} s at {args.fps:g} fps) of "
          f"{' '.join(progression.chords)} in {time.perf_counter() - t0:.2f} s (incl. compilation); "
          f"a in [{float(np.min(frames.a)):.3f}, {float(np.max(frames.a)):.3f}]")
    if args.frames_out:
        write_json(args.frames_out, frames_to_json(frames, progression, args.fps, motion, str(args.table),
                                                    hand=poses.hand),
                   "frames")
        print(f"wrote {args.frames_out}")
    if args.no_video:
        return 0
    neck = NeckGeometry.from_json(table["neck"]) if "neck" in table else NeckGeometry()
    t0 = time.perf_counter()
    if args.backend == "opencv":
        hand_len = hand_length_of(poses.hand)     # only the cylinder radii use it
        kw = {} if view is None else {"view": view}
        r = renderer_for(np.asarray(frames.landmarks_mm), neck, size[0], size[1], hand_len, **kw)
        n_written = write_video(out, r.render_all(frames.landmarks_mm, reuse_buffer=True), args.fps,
                                png_dir=args.png_dir)
    else:
        save_animation(frames, progression, out, neck=neck, fps=args.fps)
        n_written = n
    print(f"wrote {out} ({n_written} frames, {args.backend}, {time.perf_counter() - t0:.2f} s)"
          + (f" and PNG frames in {args.png_dir}" if args.png_dir and args.backend == "opencv" else ""))
    return 0
