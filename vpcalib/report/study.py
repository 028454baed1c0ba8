"""Figures of a study summary (``vpcalib report --study``): the population of calibrated parameters.

Takes the summary JSON (``data_schema/study_summary.schema.json``), not the
study stage's code: the report package rests below the study package.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import numpy as np

from vpcalib.core.io import output_lock, read_json
from vpcalib.report.build import ReportResult, _Collector, _plt, write_documents

#: Parameters per population figure (panels of 4 columns).
PANELS_PER_FIGURE = 16


def population_figure(entries: list, title: str):
    """Panels, one per θ entry: each player's value (posterior median, or the optimum) and 90 % interval.

    Parameters
    ----------
    entries : list of dict   ``population`` items of a study summary
    """
    plt = _plt()
    n = len(entries)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    players = sorted({r["player"] for e in entries for r in e["players"]})
    y_of = {p: k for k, p in enumerate(players)}
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 0.9 + 0.28 * len(players) * rows + 0.6 * rows),
                             squeeze=False, sharey=True)
    for ax, e in zip(axes.ravel(), entries):
        for r in e["players"]:
            y = y_of[r["player"]]
            x = r.get("median", r["value"])
            post = r.get("interval") == "posterior 90%"
            if r.get("lo") is not None:
                ax.plot([r["lo"], r["hi"]], [y, y], color="C0" if post else "C1", lw=2)
            ax.plot([x], [y], "o", color="k", ms=3)
        ax.axvline(e["mean"], color="0.6", lw=0.8, ls="--")
        ax.set_title(e["name"], fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_yticks(range(len(players)), players)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def headline_figure(players: list):
    """Per player: calibration fit and held-out RMS (deg), and each stage's wall time (s)."""
    plt = _plt()
    names = [p["name"] for p in players]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 0.8 + 0.3 * len(names)), sharey=True)
    y = np.arange(len(names))
    fit = [p["headline"].get("fit_rms_deg") or np.nan for p in players]
    held = [p["headline"].get("heldout_rms_deg") or np.nan for p in players]
    a1.barh(y - 0.2, fit, 0.4, label="fit RMS")
    a1.barh(y + 0.2, held, 0.4, label="held-out RMS")
    a1.set_xlabel("joint-angle RMS (deg)")
    a1.set_yticks(y, names)
    a1.legend(fontsize=7)
    left = np.zeros(len(names))
    stages = list(dict.fromkeys(s["name"] for p in players for s in p["stages"]))
    for k, s in enumerate(stages):
        t = np.array([next((q["seconds"] for q in p["stages"] if q["name"] == s), 0.0) for p in players])
        a2.barh(y, t, 0.6, left=left, label=s, color=f"C{k}")
        left += t
    failed = [k for k, p in enumerate(players) if p["status"] != "finished"]
    for k in failed:
        a2.text(left[k], k, "  failed", va="center", color="C3", fontsize=7)
    a2.set_xlabel("stage wall time (s; 'up-to-date' stages ~0)")
    a2.legend(fontsize=7)
    fig.tight_layout()
    return fig


def build_study_report(summary_path, out_dir, *, embed: bool = True,
                       progress: Callable[[str], None] | None = None) -> ReportResult:
    """report.html + report.pdf of a study summary: headline numbers per player, the population."""
    say = progress or (lambda m: None)
    doc = read_json(summary_path, "study_summary")
    out = Path(out_dir)
    with output_lock(out, "this report"):   # a second report into this folder meanwhile: refused
        return _build_study_report(doc, out, embed, say)


def _build_study_report(doc: dict, out: Path, embed: bool, say) -> ReportResult:
    col = _Collector(out / "figures", say)
    if doc["players"]:
        col.add_fig("Players", headline_figure(doc["players"]), "Players",
                    "Left: the calibration's fit RMS and held-out RMS of each finished player. Right: wall "
                    "time of each stage (stages kept from an earlier run take ~0 s).", "players")
    pop = doc["population"]
    if not pop:
        col.skip("Population", "no player finished its calibration")
    for k in range(0, len(pop), PANELS_PER_FIGURE):
        part = pop[k:k + PANELS_PER_FIGURE]
        col.add_fig("Population", population_figure(part, "calibrated parameters across players"),
                    f"Population {k // PANELS_PER_FIGURE + 1}",
                    "Each θ entry across players: dot, the posterior median (or the calibration optimum); bar, "
                    "the 90 % interval (blue: posterior 5-95 %, orange: Laplace ±1.645 SE; none: "
                    "undetermined); dashed, the mean across players.", f"population_{k // PANELS_PER_FIGURE}")
    numbers = {"players": doc["n_players"], "finished": doc["n_finished"], "scheduler": doc["scheduler"],
               "workers": doc.get("n_workers"), "wall time (s)": doc["wall_s"]}
    html_path, pdf_path = write_documents(out, "vpcalib study", col.figures, col.skipped, numbers, embed=embed)
    return ReportResult(html=html_path, pdf=pdf_path, figures=col.figures, skipped=col.skipped, numbers=numbers)


__all__ = ["build_study_report", "population_figure", "headline_figure"]
