"""Figures of the posterior, for the report stage.

Every function saves one figure (PNG by default, by the suffix of ``out``)
with a title, axis units and a one-line caption under the plot, and returns
a :class:`Figure` (path and caption) so the report can list it. matplotlib
(Agg) and ``corner`` are imported here only.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpcalib.core.hand import DOF_NAMES, FINGER_NAMES


@dataclass(frozen=True)
class Figure:
    """A saved figure: where, and its one-line caption."""

    path: str
    caption: str


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out, caption: str) -> Figure:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # below everything (bbox_inches="tight" grows the canvas to include it)
    fig.text(0.5, -0.04, caption, ha="center", va="top", fontsize=8, wrap=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return Figure(str(out), caption)


def corner_plot(draws: np.ndarray, names, out, *, truths=None, max_params: int = 10,
                title: str = "Posterior of the calibrated parameters") -> Figure:
    """Corner plot of posterior draws (M, P); the ``max_params`` widest-ranging
    (in posterior sd relative to |median|, i.e. least pinned down) are shown
    when P is larger, so the figure stays readable.

    ``truths`` (P,), e.g. a synthetic player's θ, are drawn as lines.
    """
    import corner

    draws = np.asarray(draws, float)
    names = list(names)
    idx = np.arange(draws.shape[1])
    if draws.shape[1] > max_params:
        rel = draws.std(0) / (np.abs(np.median(draws, 0)) + 1e-3)
        idx = np.sort(np.argsort(-rel)[:max_params])
    fig = corner.corner(draws[:, idx], labels=[names[i] for i in idx],
                        truths=None if truths is None else np.asarray(truths)[idx],
                        quantiles=[0.05, 0.5, 0.95], show_titles=True, title_fmt=".3g",
                        title_kwargs={"fontsize": 7}, label_kwargs={"fontsize": 7})
    fig.suptitle(title + f" ({len(idx)} of {draws.shape[1]} parameters, {draws.shape[0]} draws)",
                 fontsize=10, y=1.02)
    cap = ("Marginals and pairwise densities of the posterior draws; dashed lines: 5/50/95 % "
           "quantiles; units as in the parameter names (a⁰ normalised, log-weights natural log)"
           + ("; blue lines: true values" if truths is not None else "") + ".")
    return _save(fig, out, cap)


def trace_plot(chain: np.ndarray, names, out, *, discard: int = 0, max_params: int = 8,
               title: str = "Walker traces") -> Figure:
    """Trace of every walker for the first ``max_params`` parameters (N, W, P)."""
    plt = _plt()
    chain = np.asarray(chain, float)
    k = min(max_params, chain.shape[2])
    fig, axes = plt.subplots(k, 1, figsize=(8, 1.3 * k + 0.8), sharex=True, squeeze=False)
    steps = np.arange(chain.shape[0])
    for i in range(k):
        ax = axes[i, 0]
        ax.plot(steps, chain[:, :, i], lw=0.4, alpha=0.4, color="k")
        if discard:
            ax.axvline(discard, color="r", lw=0.8, ls="--")
        ax.set_ylabel(list(names)[i], fontsize=7)
        ax.tick_params(labelsize=7)
    axes[-1, 0].set_xlabel("step")
    fig.suptitle(f"{title} ({chain.shape[1]} walkers, {chain.shape[0]} steps)", fontsize=10)
    cap = (f"Each line is one walker; {k} of {chain.shape[2]} parameters shown"
           + (f"; red dashed line: end of burn-in ({discard} steps) discarded in the summary" if discard
              else "") + ".")
    return _save(fig, out, cap)


def tau_plot(lengths: np.ndarray, tau: np.ndarray, names, out, *, tau_factor: float = 50.0,
             title: str = "Autocorrelation time against chain length") -> Figure:
    """τ estimates on growing prefixes (K,), (K, P) with the N / tau_factor line."""
    plt = _plt()
    lengths = np.asarray(lengths, float)
    tau = np.asarray(tau, float)
    fig, ax = plt.subplots(figsize=(6, 4))
    for i in range(tau.shape[1]):
        ax.loglog(lengths, tau[:, i], lw=0.8, alpha=0.6)
    ax.loglog(lengths, lengths / tau_factor, "k--", lw=1.2, label=f"N / {tau_factor:g}")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("chain length N (steps)")
    ax.set_ylabel("integrated autocorrelation time τ (steps)")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    cap = (f"One line per parameter ({tau.shape[1]}); the chain has converged when every τ "
           f"lies below the dashed line (N >= {tau_factor:g} τ) and has flattened.")
    return _save(fig, out, cap)


def predictive_bands(table: dict, out, *, ids=None, truth_a: dict | None = None, max_chords: int = 6,
                     title: str = "Posterior-predictive joint angles") -> Figure:
    """Per chord, the 20 joint angles (deg) with the 90 % predictive band.

    ``table`` is a posterior-predictive pose table (it has ``angles_rad_q05``
    / ``angles_rad_q95``); ``truth_a`` optionally maps a position id to true
    joint angles (5, 4) rad (a synthetic player's), drawn as crosses.
    """
    plt = _plt()

    entries = [e for e in table["positions"] if e["status"] != "invalid" and "angles_rad_q05" in e]
    if ids is not None:
        entries = [e for e in entries if e["id"] in set(ids)]
    entries = entries[:max_chords]
    if not entries:
        raise ValueError("no posterior-predictive entries to plot")
    n = len(entries)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.8 * n + 1.0), sharex=True, squeeze=False)
    x = np.arange(20)
    labels = [f"{FINGER_NAMES[i][:2]}.{DOF_NAMES[i][j]}" for i in range(5) for j in range(4)]
    for ax, e in zip(axes[:, 0], entries):
        # deviations from the predictive mean: the bands (~1 deg) would be
        # invisible on the full 0-90 deg scale
        mid = np.degrees(np.ravel(e.get("angles_rad_mean", e["angles_rad"])))
        lo = np.degrees(np.ravel(e["angles_rad_q05"])) - mid
        hi = np.degrees(np.ravel(e["angles_rad_q95"])) - mid
        sd = np.degrees(np.ravel(e["angles_rad_std"])) if "angles_rad_std" in e else None
        ax.bar(x, hi - lo, bottom=lo, width=0.7, alpha=0.35, label="90 % band")
        if sd is not None:
            ax.errorbar(x, np.zeros(20), yerr=sd, fmt="o", ms=2.5, lw=0.8, label="mean ± sd")
        if truth_a and e["id"] in truth_a:
            ax.plot(x, np.degrees(np.ravel(truth_a[e["id"]])) - mid, "x", color="k", ms=4, label="true")
        ax.axhline(0, color="k", lw=0.4)
        ax.set_ylabel(f"{e['id']}\nangle − mean (deg)", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1, 0].set_xticks(x)
    axes[-1, 0].set_xticklabels(labels, rotation=90, fontsize=6)
    axes[-1, 0].set_xlabel("degree of freedom (finger.joint)")
    fig.suptitle(f"{title} ({table.get('posterior', {}).get('n_draws', '?')} posterior draws)",
                 fontsize=10)
    cap = ("Each chord's joint angles relative to their posterior-predictive mean: 5-95 % range over "
           "the draws (bars) and ± 1 sd (error bars), from the core minimiser at each draw.")
    return _save(fig, out, cap)
