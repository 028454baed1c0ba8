"""Interleaved timing of `minimize_batch` solvers, from one or several vpcalib trees.

One worker process per solver (its own PYTHONPATH tree, the persistent
compilation cache off), each compiled once (cold compile time printed), then
timed in turns, ROUNDS times (best of 3 each; the order reversed every other
round), so that the load of a shared machine falls on all alike; prints each
round's process CPU ms a chord, the median ratio to the first solver and the
ratio of the bests (and the same of the wall time), and
each solver's convergence, steps and energies against the first's. N random
chords (seed 0), or the built-in library with N = 0. A tree for a commit:
`mkdir /tmp/ref && git archive COMMIT vpcalib | tar -x -C /tmp/ref`.

    python scripts/bench_solve_ab.py ROUNDS N TREE:EXPR [TREE:EXPR ...]

EXPR is evaluated in `vpcalib.core.solve` (with `replace` = dataclasses.replace),
e.g. `/tmp/ref:EXACT_NEWTON .:"replace(EXACT_NEWTON, shrink=(16, 64))"`.
"""
import json
import os
import subprocess
import sys

import numpy as np

WORKER = r'''
import dataclasses, sys, json, time, numpy as np
from vpcalib.core._jax import jax
from vpcalib.core import solve
from vpcalib.core.chords import analyse, random_positions, stack_targets, load_library
from vpcalib.core.hand import hand_from_length
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import paper
neck, hand, p = NeckGeometry(), hand_from_length(), paper()
n = int(sys.argv[1]); expr = sys.argv[2]
if n > 0:
    ts = [a.targets for a in (analyse(c, neck) for c in random_positions(n, seed=0)) if a.targets is not None]
else:
    ts = [a.targets for a in (analyse(c, neck) for c in load_library("builtin")) if a.targets is not None]
T = stack_targets(ts)
s = eval(expr, dict(vars(solve), replace=dataclasses.replace))
jax.config.update("jax_enable_compilation_cache", False)
t0, c0 = time.perf_counter(), time.process_time()
solve.minimize_batch.lower(p, T, hand, s).compile()
cw, cc = time.perf_counter() - t0, time.process_time() - c0
sol = jax.block_until_ready(solve.minimize_batch(p, T, hand, s))
print(json.dumps(dict(compile_wall=cw, compile_cpu=cc, energy=np.asarray(sol.energy).tolist(),
      conv=np.asarray(sol.converged).tolist(), steps=np.asarray(sol.n_steps).tolist())), flush=True)
for line in sys.stdin:
    best_w, best_c = np.inf, np.inf
    for _ in range(int(line)):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(solve.minimize_batch(p, T, hand, s))
        best_w, best_c = min(best_w, time.perf_counter() - t0), min(best_c, time.process_time() - c0)
    print(json.dumps(dict(wall=best_w, cpu=best_c)), flush=True)
'''
rounds, n = int(sys.argv[1]), int(sys.argv[2])
specs = sys.argv[3:]
procs = []
for sp in specs:
    tree, expr = sp.split(":", 1)
    tree = os.path.abspath(tree)
    env = dict(os.environ, VPCALIB_JAX_CACHE="", PYTHONPATH=tree)
    procs.append(subprocess.Popen([sys.executable, "-c", WORKER, str(n), expr], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=env, cwd=tree))
info = [json.loads(p.stdout.readline()) for p in procs]
m = len(info[0]["energy"])
e0 = np.asarray(info[0]["energy"])
print(f"chords {m}, load {os.getloadavg()[0]:.1f}")
for sp, inf in zip(specs, info):
    e = np.asarray(inf["energy"]); r = (e - e0) / np.abs(e0)
    st = np.asarray(inf["steps"])
    print(f"  {sp[-60:]:60s} compile {inf['compile_cpu']:5.2f} s CPU ({inf['compile_wall']:5.2f} wall)  conv {100*np.mean(inf['conv']):5.1f} %  "
          f"steps mean {st.mean():.2f} med {np.median(st):.0f} max {st.max()}  E vs 1st: max {r.max():.1e} min {r.min():.1e} higher>1e-9 {np.sum(r>1e-9)}")
cpu = [[] for _ in procs]; wall = [[] for _ in procs]
for k in range(rounds):
    order = list(range(len(procs))) if k % 2 == 0 else list(reversed(range(len(procs))))
    for i in order:
        procs[i].stdin.write("3\n"); procs[i].stdin.flush()
        d = json.loads(procs[i].stdout.readline())
        cpu[i].append(1e3 * d["cpu"] / m); wall[i].append(1e3 * d["wall"] / m)
for i, sp in enumerate(specs):
    ratio = np.asarray(cpu[i]) / np.asarray(cpu[0])
    print(f"  {sp[-60:]:60s} CPU ms/chord {' '.join(f'{c:.3f}' for c in cpu[i])}  ratio median "
          f"{np.median(ratio):.3f}, of the bests {min(cpu[i]) / min(cpu[0]):.3f}; wall ms/chord median "
          f"{np.median(wall[i]):.3f}, ratio of the bests {min(wall[i]) / min(wall[0]):.3f}")
print(f"load {os.getloadavg()[0]:.1f}")
for p in procs:
    p.stdin.close(); p.wait()
