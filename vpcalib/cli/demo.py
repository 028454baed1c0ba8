"""``vpcalib demo``: the whole pipeline on a built-in synthetic player."""
from __future__ import annotations

from vpcalib.cli.args import SEED, int_range, output_dir
from vpcalib.core.errors import InputError
from vpcalib.demo.pipeline import STAGES, DemoSettings, format_result, run_demo


def add_parser(sub):
    p = sub.add_parser("demo", help="run the whole pipeline on a built-in synthetic player",
                       description="Synthetic ChArUco photos -> camera; chord photos -> measurement -> "
                                   "calibration -> posterior (short chain) -> pose table -> animation -> "
                                   "report, on the built-in default player. Deterministic for --seed. Ends "
                                   "with where the report is and the headline numbers.")
    p.add_argument("--out", default="demo_out", type=output_dir(), help="output folder (default demo_out)")
    p.add_argument("--seed", type=SEED, default=0, help="photos, noise, hold-out and sampler seed")
    p.add_argument("--small", "--reduced", dest="small", action="store_true",
                   help="reduced size (10 chords, 6 board views, 60 sampler steps), for tests and a quick look")
    p.add_argument("--steps", type=int_range(2, 100_000), default=None, help="emcee step budget (default 600, --small 60)")
    p.add_argument("--stages", default=None,
                   help="comma-separated subset of synth,camera,measure,calibrate,sample,table,animate,report "
                        "(the others reuse what an earlier run left in --out)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    from dataclasses import replace

    s = DemoSettings.small(args.seed) if args.small else DemoSettings.full(args.seed)
    if args.steps is not None:
        s = replace(s, sample_steps=args.steps)
    stages = STAGES
    if args.stages:
        stages = tuple(x.strip() for x in args.stages.split(",") if x.strip())
        bad = [x for x in stages if x not in STAGES]
        if bad:
            raise InputError(f"unknown stage {bad[0]!r}", field="--stages", fix=f"use {','.join(STAGES)}")
    res = run_demo(args.out, s, stages=stages)
    print(format_result(res))
    return 0 if all(st == "ok" for _, st, _, _ in res.stages) else 1
