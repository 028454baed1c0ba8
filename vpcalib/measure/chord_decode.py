"""The pressed (string, fret) set of a hand, decoded jointly over a chord library.

Snapping each press point to its nearest cell on its own leaves a finger
near a cell border on the wrong string about as often as on the right one
(the press point's spread, :data:`vpcalib.measure.press.PAD_SD_MM`, is a
good fraction of a string spacing). Fingers are not independent: a fretting
hand forms a chord shape. :func:`decode_positions` scores every position of a
chord library (all of it: every key and suffix, NOT only the labelled chord)
by the probability that each visible finger's press point lies in the cell
the position puts it in (the same Gaussian cell mass as
:func:`vpcalib.measure.locate.cell_confidence`), a visible finger the
position leaves free costing :data:`FREE_LOGP` (it hovers or is raised), and
returns the best position's pressed set with its posterior share among all
positions. Where no position explains the fingers at least as well as the
independent snap does within :data:`MAX_LOSS_NATS`, the decode is refused
(the independent answer stands, flagged), so a shape missing from the
library is never forced onto one.
"""
from __future__ import annotations

import math

import numpy as np

from vpcalib.core.neck import N_STRINGS, NeckGeometry

#: log-probability of a visible finger that does not press (free in the position).
#: Chosen on the even-numbered real photos (scripts/diagnose_chords.py).
FREE_LOGP = math.log(0.05)
#: Largest log-likelihood loss (nats) of the decoded position against the
#: independent per-finger snap before the decode is refused.
MAX_LOSS_NATS = 6.0
_FLOOR = 1e-6


def normal_cdf(z):
    """Standard normal CDF of ``z`` (scalar or array; ±inf give 0 and 1)."""
    return 0.5 * (1.0 + np.vectorize(math.erf)(np.asarray(z, float) / math.sqrt(2.0)))


def cell_log_mass(x_mm: float, y_mm: float, sd_mm: float, neck: NeckGeometry, max_fret: int) -> np.ndarray:
    """log P(press point in cell (string index s, fret n)) (6, max_fret + 1), under an
    isotropic Gaussian of ``sd_mm`` around (x_mm, y_mm) (fret 0 = behind the nut)."""
    x = max(float(x_mm), 0.0)
    ys = np.array([float(neck.string_y(s, x)) for s in range(N_STRINGS)])
    mid = 0.5 * (ys[1:] + ys[:-1])
    lo_y = np.concatenate([[-np.inf], mid])
    hi_y = np.concatenate([mid, [np.inf]])
    py = normal_cdf((hi_y - y_mm) / sd_mm) - normal_cdf((lo_y - y_mm) / sd_mm)
    edges = np.concatenate([[-np.inf], [float(neck.fret_x(n)) for n in range(0, max_fret)], [np.inf]])
    px = normal_cdf((edges[1:] - x_mm) / sd_mm) - normal_cdf((edges[:-1] - x_mm) / sd_mm)
    return np.log(np.maximum(py, _FLOOR))[:, None] + np.log(np.maximum(px, _FLOOR))[None, :]


def position_table(positions: list, tips_of) -> tuple:
    """(P, 4) string index per finger (-1 = free) and (P, 4) fret of a library's positions,
    from ``tips_of(position)`` -> {finger 1..4: (string number, fret)}."""
    S = np.full((len(positions), 4), -1, int)
    F = np.zeros((len(positions), 4), int)
    for i, pos in enumerate(positions):
        for f, (sn, n) in tips_of(pos).items():
            if 1 <= f <= 4:
                S[i, f - 1] = N_STRINGS - sn
                F[i, f - 1] = n
    return S, F


def decode_positions(press_mm, sd_mm, neck: NeckGeometry, table: tuple, *, free_logp: float = FREE_LOGP,
                     max_loss_nats: float = MAX_LOSS_NATS) -> dict:
    """The best library position for the visible fingers' press points.

    Parameters
    ----------
    press_mm : (4, 2) float, mm (x, y); NaN rows = finger not visible
    sd_mm : (4,) float, mm: each press point's 1-sigma uncertainty
    table : from :func:`position_table`
    free_logp, max_loss_nats : float
        See :data:`FREE_LOGP`, :data:`MAX_LOSS_NATS`.

    Returns
    -------
    dict: ``best`` (row index or None when refused), ``share`` (posterior share of the
    positions with the best one's pressed set), ``loss_nats`` (against the independent
    snap), ``pressing`` (4,) bool, ``cells`` (4,) of (string number, fret) or None.
    """
    S, F = table
    press = np.asarray(press_mm, float)
    vis = np.all(np.isfinite(press), axis=1)
    max_fret = int(min(F.max(initial=1) + 1, neck.n_frets))
    score = np.zeros(len(S))
    indep = 0.0
    for k in np.nonzero(vis)[0]:
        lm = cell_log_mass(press[k, 0], press[k, 1], float(sd_mm[k]), neck, max_fret)
        indep += max(float(lm.max()), free_logp)
        used = S[:, k] >= 0
        score += np.where(used, lm[np.clip(S[:, k], 0, None), np.clip(F[:, k], 0, max_fret)], free_logp)
    if not vis.any() or len(S) == 0:
        return {"best": None, "share": 0.0, "loss_nats": None, "pressing": vis, "cells": [None] * 4}
    best = int(np.argmax(score))
    loss = indep - float(score[best])
    key = [(int(S[best, k]), int(F[best, k])) if vis[k] else None for k in range(4)]
    same = np.all([(~vis[k]) | ((S[:, k] == S[best, k]) & ((S[:, k] < 0) | (F[:, k] == F[best, k])))
                   for k in range(4)], axis=0)
    w = np.exp(score - score.max())
    share = float(w[same].sum() / w.sum())
    cells = [None if (not vis[k] or key[k][0] < 0) else (N_STRINGS - key[k][0], key[k][1]) for k in range(4)]
    pressing = np.array([vis[k] and key[k][0] >= 0 for k in range(4)])
    return {"best": None if loss > max_loss_nats else best, "share": share, "loss_nats": loss,
            "pressing": pressing, "cells": cells}
