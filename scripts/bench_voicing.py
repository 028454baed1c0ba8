"""Benchmark: plan the voicings of a 64-chord progression over chords-db.

    VPCALIB_JAX_CACHE=... .venv/bin/python scripts/bench_voicing.py [--chords ../shared/data/chords-db/guitar.json]
        [--length 64] [--repeat 3]

A progression of ``--length`` chords drawn at random (seeded) from a
vocabulary of common chords is planned by :func:`vpcalib.voicing.plan.plan_voicings`
with the paper's parameters: every position of each chord in the library is
solved (one batched core solve), every candidate pair of consecutive chords
is costed (one batched Hermite call) and the plan is found by dynamic
programming. Start-up (imports, reading the library, one planning run that
compiles the programs) is timed apart; then ``--repeat`` progressions with
other seeds (same vocabulary) are planned and timed, with a breakdown of one
run into solving, change costs and the DP. Goal: <= 2 s a plan after start-up.

With ``--draws M`` (e.g. 32) it also times planning with a posterior
(:func:`vpcalib.voicing.expected.plan_voicings_posterior`) on ``--posterior-progression``
(default ``C G Am F``), with M hand-made draws (the paper's gamma and alpha
scaled by log-normal factors, sd 0.3): the first run (compiles), then
``--repeat`` runs.
"""
from __future__ import annotations

import argparse
import itertools
import random
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VOCABULARY = ["C", "G", "Am", "F", "D", "Em", "E", "A", "Dm", "B7", "G7", "C7", "Bm", "F#m", "E7", "A7"]


def progression_text(length: int, seed: int) -> str:
    rng = random.Random(seed)
    return " ".join(f"{rng.choice(VOCABULARY)}:{rng.choice([1, 1, 2])}" for _ in range(length))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chords", default=str(ROOT.parent / "shared" / "data" / "chords-db" / "guitar.json"))
    ap.add_argument("--length", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--draws", type=int, default=0, help="also time a posterior plan with this many draws")
    ap.add_argument("--posterior-progression", default="C:1 G:1 Am:1 F:2")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    import numpy as np

    from vpcalib.core.chords import load_library
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table
    from vpcalib.motion.animate import parse_progression
    from vpcalib.voicing.cost import VoicingConfig, pair_table
    from vpcalib.voicing.plan import candidates, plan_voicings, viterbi
    t_import = time.perf_counter() - t0

    t0 = time.perf_counter()
    lib = load_library(args.chords)
    t_lib = time.perf_counter() - t0
    params = paper()

    t0 = time.perf_counter()
    warm = plan_voicings(parse_progression(progression_text(args.length, 0)), lib, params,
                         chords_source=args.chords)
    t_warm = time.perf_counter() - t0
    n_pos = len(warm.table["positions"])
    print(f"start-up: import {t_import:.2f} s, read {len(lib)} positions {t_lib:.2f} s, "
          f"first plan (compiles) {t_warm:.2f} s; {args.length} chords, {n_pos} positions considered, "
          f"{warm.table['summary']['ok']} reachable")

    times = []
    for seed in range(1, args.repeat + 1):
        prog = parse_progression(progression_text(args.length, seed))
        t0 = time.perf_counter()
        r = plan_voicings(prog, lib, params, chords_source=args.chords)
        times.append(time.perf_counter() - t0)
        n_pairs = sum(p.size for p in r.pairwise)
        print(f"plan {seed}: {times[-1]:.3f} s ({len(r.table['positions'])} positions, {n_pairs} candidate "
              f"changes), cost {r.doc['total_cost']:.1f}: {' '.join(r.doc['positions'][:12])} ...")

    # Breakdown of the last run, the same steps plan_voicings takes.
    cfg = VoicingConfig()
    t0 = time.perf_counter()
    cand = candidates(prog, lib, args.chords)
    positions = list({p.id: p for ps in cand.values() for p in ps}.values())
    table = build_table(positions, params)
    t_solve = time.perf_counter() - t0
    entries = {e["id"]: e for e in table["positions"]}
    steps = r.steps
    pairs = [(i, j) for a, b in itertools.pairwise(steps) for i in a for j in b]
    t0 = time.perf_counter()
    pair_table(pairs, entries, params, cfg)
    t_pairs = time.perf_counter() - t0
    t0 = time.perf_counter()
    viterbi(r.unary, r.pairwise)
    t_dp = time.perf_counter() - t0
    print(f"breakdown: solve {len(positions)} positions {t_solve:.3f} s, {len(set(pairs))} distinct changes "
          f"{t_pairs:.3f} s, dynamic programme {1e3 * t_dp:.2f} ms")
    best, med = min(times), float(np.median(times))
    print(f"{args.length}-chord plan after start-up: best {best:.3f} s, median {med:.3f} s "
          f"(goal <= 2 s: {'met' if med <= 2.0 else 'NOT met'})")
    if args.draws > 0:
        bench_posterior(lib, args)


def bench_posterior(lib, args):
    import numpy as np

    from vpcalib.core.params import paper
    from vpcalib.motion.animate import parse_progression
    from vpcalib.voicing.expected import plan_voicings_posterior, stack_params

    p = paper()
    rng = np.random.default_rng(0)
    draws = stack_params([p.replace(gamma=np.asarray(p.gamma) * np.exp(rng.normal(0, 0.3, np.shape(p.gamma))),
                                    alpha=np.asarray(p.alpha) * np.exp(rng.normal(0, 0.3, np.shape(p.alpha))))
                          for _ in range(args.draws)])
    prog = parse_progression(args.posterior_progression)
    times = []
    for k in range(args.repeat + 1):
        t0 = time.perf_counter()
        r = plan_voicings_posterior(prog, lib, draws, p, chords_source=args.chords)
        times.append(time.perf_counter() - t0)
    n_c = len({c for s in r.steps for c in s})
    post = r.doc["posterior"]
    print(f"posterior plan, {args.draws} draws, {len(prog.items)} chords ({n_c} candidates, "
          f"{n_c * args.draws} solves): first {times[0]:.2f} s (compiles), then median "
          f"{float(np.median(times[1:])):.3f} s; {' '.join(r.doc['positions'])}, best in "
          f"{100 * post['plan_win_fraction']:.0f} % of draws")


if __name__ == "__main__":
    main()
