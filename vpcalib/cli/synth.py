"""``vpcalib synth``: synthetic chord photos and ChArUco board photos with ground truth."""
from __future__ import annotations

from vpcalib.cli.args import SEED, checked, finite_float, input_file, int_range, output_dir, output_file
from vpcalib.core.chords import load_library, select
from vpcalib.core.errors import InputError
from vpcalib.core.player import load_player, save_player
from vpcalib.photos.board import parse_board
from vpcalib.photos.synth import VIEW_POSES, RenderSettings, default_camera, render_synthetic_set


def add_parser(sub):
    p = sub.add_parser("synth", help="render synthetic chord and board photos with ground truth",
                       description="Render, per chord, a photo of a synthetic player's hand (true pose = the "
                                   "energy minimum under the player's parameters) with coloured landmark "
                                   "markers and ArUco neck markers, plus ChArUco board photos; write "
                                   "truth.json (data_schema/synth_truth.schema.json) beside the images.")
    p.add_argument("--player", default="default", type=input_file(presets=("default",)), help="'default' or a player JSON (docs/photos.md)")
    p.add_argument("--chords", default="builtin", type=input_file(presets=("builtin",)), help="'builtin' or a chord-database JSON file")
    p.add_argument("--select", default=None, help="comma-separated position ids (e.g. 'C,G,Am')")
    p.add_argument("--out", required=True, type=output_dir(), help="output folder")
    p.add_argument("--seed", type=SEED, default=0, help="camera poses, lighting and noise seed")
    p.add_argument("--board-views", type=int_range(0, 200), default=12, help="ChArUco board photos (0: none)")
    p.add_argument("--board", default="default", type=checked(parse_board, "board spec"), help="board spec for the board photos")
    p.add_argument("--width", type=int_range(160, 8192), default=1280, help="image width px (intrinsics scale with it)")
    p.add_argument("--height", type=int_range(120, 8192), default=960, help="image height px")
    p.add_argument("--noise", type=finite_float(0, 255), default=2.0, help="image noise sigma, grey levels")
    p.add_argument("--blur", type=finite_float(0, 20), default=0.6, help="blur sigma, px")
    p.add_argument("--views", default="top,side",
                   help="camera rig of the chord photos: comma-separated views ('top': above the "
                        "fretboard; 'side': low on the treble side, sees the thumb); several views give "
                        "<shot>.view<N>.png, fitted together by 'vpcalib measure'")
    p.add_argument("--no-markers", action="store_true",
                   help="render the hand in skin only, without the coloured landmark markers "
                        "(photos for `vpcalib measure --landmarks detector`)")
    p.add_argument("--save-player", default=None, type=output_file(), help="also write the player used (a template to edit)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys

    if args.width < 160 or args.height < 120:
        raise InputError("image too small (min 160x120)", field="--width/--height")
    if args.board_views < 0:
        raise InputError("must be >= 0", field="--board-views")
    if args.noise < 0 or args.blur < 0:
        raise InputError("must be >= 0", field="--noise/--blur")
    player = load_player(args.player)
    lib = load_library(args.chords)
    if args.select:
        lib = select(lib, [s.strip() for s in args.select.split(",") if s.strip()], path=str(args.chords))
    if not lib:
        raise InputError("no chord positions to render", path=str(args.chords))
    board = args.board

    views = tuple(v.strip() for v in args.views.split(",") if v.strip())
    if not views or any(v not in VIEW_POSES for v in views):
        raise InputError(f"unknown view in {args.views!r}", field="--views",
                         fix=f"comma-separated names from {', '.join(sorted(VIEW_POSES))}")
    settings = RenderSettings(noise_sigma=args.noise, blur_sigma_px=args.blur, views=views,
                              markers=not args.no_markers)

    def progress(k, n):
        if not args.quiet:
            print(f"\rrendering {k}/{n}", end="" if k < n else "\n", file=sys.stderr, flush=True)

    res = render_synthetic_set(player, lib, args.out, args.seed,
                               camera=default_camera((args.width, args.height)), board=board,
                               n_board_views=args.board_views, settings=settings,
                               chords_source=str(args.chords), progress=progress)
    if args.save_player:
        save_player(player, args.save_player)
    for cid, why in res.skipped:
        print(f"skipped {cid}: {why}", file=sys.stderr)
    photos = res.truth["photos"]
    nvis = [sum(p["visible"]) for p in photos]
    print(f"wrote {len(photos)} chord photos ({len(views)} view(s) a chord; visible"
          f" landmarks {min(nvis) if nvis else 0}-"
          f"{max(nvis) if nvis else 0} of 21), {len(res.board_images)} board photos and "
          f"{res.out_dir / 'truth.json'}")
    return 0 if photos or res.board_images else 1
