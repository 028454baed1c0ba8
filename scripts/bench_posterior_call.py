"""Cost of one call of the benchmark posterior's density: what every HMC step pays (not a test).

The benchmark calibration of ``scripts/bench_sample.py --sharing default`` (12 chords, 34
parameters), 16 walkers a call: ms a call of the value and gradient (HMC's leapfrog call) and of
the value alone, best of 3 over 10 walker sets drawn from the Laplace approximation at 1× and 2×
its covariance (a chain's walkers, not only θ̂'s neighbourhood), compiled before the timing. With
``--ref COMMIT`` the same measurement runs for that commit's ``vpcalib`` (``git archive``) and this
tree in turn, ``--rounds`` times each in fresh processes, and prints the ratios of the medians.

    python scripts/bench_posterior_call.py [--ref 4ac6d99] [--rounds 2]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_compile import ROOT, extract  # the git archive of a commit's vpcalib
from bench_sample import CHORDS_12  # the benchmark calibration's chords


def measure(walkers: int = 16) -> dict:
    import vpcalib

    print(f"vpcalib from {Path(vpcalib.__file__).parent}", file=sys.stderr)
    from vpcalib.calibration.config import DEFAULT_CONFIG
    from vpcalib.core.player import default_player
    from vpcalib.posterior.batched import batched_log_posterior
    from vpcalib.posterior.run import initial_walkers
    from vpcalib.posterior.synthetic import synthetic_calibration

    syn = synthetic_calibration(default_player(), CHORDS_12, sharing=DEFAULT_CONFIG["sharing"], seed=0)
    res, prob = syn.fit, syn.fit.problem
    P = len(prob.theta_names)
    f = batched_log_posterior(prob, chunk=walkers)
    p0 = initial_walkers(res.theta, res.cov, prob.lower, prob.upper, walkers, seed=0)
    t = time.perf_counter()
    f.value_and_grad(p0), f(p0)
    compile_s = time.perf_counter() - t
    rng = np.random.default_rng(0)
    chol = np.linalg.cholesky(res.cov + 1e-12 * np.eye(P))
    sets = [np.clip(res.theta + s * rng.normal(size=(walkers, P)) @ chol.T, prob.lower, prob.upper)
            for s in (1.0, 2.0) for _ in range(5)]
    out = {"compile_s": compile_s}
    for name, fn in (("value_and_grad_ms", f.value_and_grad), ("value_ms", f)):
        best = np.inf
        for _ in range(3):
            t = time.perf_counter()
            for x in sets:
                fn(x)
            best = min(best, (time.perf_counter() - t) / len(sets))
        out[name] = 1e3 * best
    out["newton_pct"], out["fallback_pct"] = 100 * f.newton_fraction, 100 * f.fallback_fraction
    return out


def _run(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONHASHSEED="0")
    code = f"import json, sys; sys.path.insert(0, {str(ROOT / 'scripts')!r}); " \
           "import bench_posterior_call as b; print('RESULT', json.dumps(b.measure()))"
    # cwd = the tree: ``python -c`` puts the working directory first on sys.path
    p = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True, check=True)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[7:])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default=None, help="a commit to compare against (git archive of its vpcalib)")
    ap.add_argument("--rounds", type=int, default=2, help="fresh processes per tree with --ref")
    args = ap.parse_args()
    if args.ref is None:
        r = measure()
        print(f"value and gradient {r['value_and_grad_ms']:.1f} ms a call, value {r['value_ms']:.1f} ms "
              f"(16 walkers; compiled in {r['compile_s']:.1f} s; Newton stage {r['newton_pct']:.1f} % of the "
              f"chords, full minimiser {r['fallback_pct']:.2f} %)")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        extract(args.ref, tmp)
        trees = {args.ref: Path(tmp), "this tree": ROOT}
        got = {k: [] for k in trees}
        for i in range(args.rounds):
            for k in (trees if i % 2 == 0 else dict(reversed(list(trees.items())))):
                got[k].append(_run(trees[k]))
                r = got[k][-1]
                print(f"  round {i + 1} {k:10s} value and gradient {r['value_and_grad_ms']:6.1f} ms, "
                      f"value {r['value_ms']:6.1f} ms, load {os.getloadavg()[0]:.1f}", flush=True)
    med = {k: {m: float(np.median([r[m] for r in v])) for m in ("value_and_grad_ms", "value_ms")}
           for k, v in got.items()}
    base = med[args.ref]
    for k, m in med.items():
        print(f"{k:10s} median value and gradient {m['value_and_grad_ms']:6.1f} ms "
              f"({m['value_and_grad_ms'] / base['value_and_grad_ms']:.3f}x), value {m['value_ms']:6.1f} ms "
              f"({m['value_ms'] / base['value_ms']:.3f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
