"""``vpcalib summarize``: a posterior chain -> posterior.json (medians, intervals, τ)."""
from __future__ import annotations

import sys

from vpcalib.cli.args import input_file, int_range, output_dir, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.io import write_json
from vpcalib.posterior.plots import corner_plot, tau_plot, trace_plot
from vpcalib.posterior.summary import format_summary, not_converged_fix, summarize_chain
from vpcalib.sampling.chain import flat_draws, read_chain, tau_history


def add_parser(sub):
    p = sub.add_parser("summarize", help="summarise a posterior chain (medians, 68/95 %% intervals, tau)",
                       description="Read a chain written by `vpcalib sample` and write the posterior "
                                   "summary (data_schema/posterior_summary.schema.json): per parameter "
                                   "median, 68 % and 95 % intervals, autocorrelation time, the "
                                   "convergence state, and thinned draws for `vpcalib table --params`. Exit "
                                   "status 3: the summary is written but the chain is NOT converged (one "
                                   "line says how to run it longer).")
    p.add_argument("chain", type=input_file(), help="posterior.h5 written by `vpcalib sample`")
    p.add_argument("--out", default="posterior.json", type=output_file(), help="summary file (JSON)")
    p.add_argument("--discard", type=int_range(0, 10_000_000), default=None, help="burn-in steps (default 2 max tau)")
    p.add_argument("--thin", type=int_range(1, 10_000_000), default=None, help="thinning (default min tau / 2)")
    p.add_argument("--draws", type=int_range(1, 100_000), default=200, help="draws kept for predictive tables")
    p.add_argument("--plots", default=None, type=output_dir(), help="folder for corner, trace and tau plots (PNG)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    if args.draws < 1:
        raise InputError("must be >= 1", field="--draws")
    for name in ("discard", "thin"):
        v = getattr(args, name)
        if v is not None and v < (0 if name == "discard" else 1):
            raise InputError("out of range", field=f"--{name}")
    doc = summarize_chain(args.chain, discard=args.discard, thin=args.thin, n_draws=args.draws)
    write_json(args.out, doc, "posterior_summary")
    print(format_summary(doc))
    if args.plots:
        for fig in posterior_figures(args.chain, doc, args.plots):
            print(f"figure {fig.path}: {fig.caption}")
    print(f"wrote {args.out}")
    c = doc["convergence"]
    if not c["converged"]:
        # done but flagged (docs/cli.md, status 3): the summary is written, its intervals are rough
        fix = not_converged_fix(doc["calibration"].get("path"), args.chain, doc["chain"]["n_steps"],
                                c["tau_max"], c["tau_factor"])
        print(f"vpcalib summarize: {c['message']} ({fix})", file=sys.stderr)
        return 3
    return 0


def posterior_figures(chain_path, doc, folder):
    """Corner, trace and τ-vs-length figures of a chain into ``folder``."""
    from pathlib import Path

    import numpy as np

    folder = Path(folder)
    chain, _ = read_chain(chain_path)
    # all kept draws (not only the summary's subset) make smoother densities
    draws, _, _ = flat_draws(chain, discard=doc["chain"]["discard"], thin=doc["chain"]["thin"])
    draws = np.asarray(draws)
    names = doc["names"]
    lengths, taus = tau_history(chain)
    figs = [corner_plot(draws, names, folder / "posterior_corner.png"),
            trace_plot(chain, names, folder / "posterior_traces.png", discard=doc["chain"]["discard"])]
    if len(lengths):
        figs.append(tau_plot(lengths, taus, names, folder / "posterior_tau.png",
                             tau_factor=doc["convergence"]["tau_factor"]))
    return figs
