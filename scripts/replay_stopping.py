"""Replay the sampler's stopping rule on stored chains (a benchmark, not a test).

For each chain file, at every check the sampler made (multiples of its
``check_every``), the verdict of the rule in :func:`vpcalib.sampling.chain.convergence`
(every τ within ``tau_rtol`` × the largest τ of the previous check's) and of
the earlier rule (every τ within ``tau_rtol`` of its *own* previous value);
prints the step at which each would have stopped. A chain is deterministic
given its seed, so a rule that stops no later than the stored chain's end
stops exactly there on a fresh run with the same seed.

Usage::

    .venv/bin/python scripts/replay_stopping.py CHAIN.h5 [CHAIN.h5 ...] [--tau-factor 50] [--tau-rtol 0.1]
"""
from __future__ import annotations

import argparse

import numpy as np

from vpcalib.sampling.chain import autocorr_time, read_chain, read_metadata, tau_moved


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("chains", nargs="+")
    ap.add_argument("--tau-factor", type=float, default=None, help="default: the chain's own setting")
    ap.add_argument("--tau-rtol", type=float, default=0.1)
    a = ap.parse_args()
    for path in a.chains:
        st = read_metadata(path).get("settings", {})
        ce = int(st.get("check_every", 100))
        factor = a.tau_factor or float(st.get("tau_factor", 50.0))
        chain, _ = read_chain(path)
        stop = {"own tau (old)": None, "largest tau (new)": None}
        prev = None
        print(f"{path}: {chain.shape[0]} steps x {chain.shape[1]} walkers, check every {ce}, {factor:g} tau")
        print(f"  {'step':>5s} {'max tau':>8s} {'length/tau':>10s} {'moved/own':>10s} {'moved/largest':>13s}")
        for n in range(ce, chain.shape[0] + 1, ce):
            tau = autocorr_time(chain[:n])
            if prev is not None and np.all(np.isfinite(tau)) and np.all(np.isfinite(prev)):
                own = float(np.max(np.abs(tau - prev) / tau))
                big = tau_moved(tau, prev)
                long_enough = n >= factor * np.max(tau)
                print(f"  {n:5d} {np.max(tau):8.2f} {n / np.max(tau):10.1f} {100 * own:9.0f}% {100 * big:12.0f}%")
                for k, rel in (("own tau (old)", own), ("largest tau (new)", big)):
                    if stop[k] is None and long_enough and rel <= a.tau_rtol:
                        stop[k] = n
            prev = tau
        for k, v in stop.items():
            print(f"  stops at ({k}): {v if v is not None else 'not within the stored chain'}")


if __name__ == "__main__":
    main()
