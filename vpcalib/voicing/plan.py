"""Which position of each chord: dynamic programming over a progression.

For a progression c_1 .. c_K (chord names, or position ids such as ``"F@1"``
to fix a position) every chord's candidates are the positions of that chord
in the library that the player reaches (pose-table status ``ok``; the others
are listed with the table's reason). A plan picks one candidate x_k per
chord and costs::

    C(x) = sum_k shape(x_k) + sum_k change_k(x_k, x_k+1)

(:mod:`vpcalib.voicing.cost`; change_k uses the k-th item's change time).
:func:`viterbi` finds the cheapest plan exactly by min-sum dynamic
programming (forward costs F_k, backward costs B_k, back-pointers), in
O(K n^2) for n candidates a chord; :func:`brute_force` enumerates every
combination (tests). F_k[i] + B_k[i] is the cost of the best plan that plays
candidate i at step k; the **runner-up** of a step is the other candidate with
the lowest such cost, so ``runner_up.extra_cost`` says how much worse the plan
gets when that chord is played the other way.

:func:`plan_voicings` solves the candidates' minima with the core
(:func:`vpcalib.core.table.build_table`, one batched solve), computes all
candidate-pair changes in one batched call and returns the plan document
(``data_schema/voicing_plan.schema.json``), which ``vpcalib animate --plan``
follows (:func:`progression_from_plan`).
"""
from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from vpcalib import __version__
from vpcalib.core.chords import ChordPosition
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import LevenbergMarquardt
from vpcalib.core.table import TIP_TOLERANCE_MM, build_table
from vpcalib.motion.animate import Progression, ProgressionItem
from vpcalib.voicing.cost import VoicingConfig, change_cost, pair_table, shape_cost, shape_terms

# --------------------------------------------------------------------------- dynamic programming

class ViterbiResult(NamedTuple):
    """The cheapest plan and, per step, the best plan cost through each candidate.

    Attributes
    ----------
    path : tuple of int
        Chosen candidate index per step.
    cost : float
        Its total cost.
    through : list of (n_k,) arrays
        F_k + B_k: cost of the best plan that plays candidate i at step k.
    """

    path: tuple
    cost: float
    through: list


def viterbi(unary, pairwise) -> ViterbiResult:
    """Min-sum dynamic programming over a chain.

    Parameters
    ----------
    unary : list of K arrays (n_k,)
        Cost of each candidate of step k.
    pairwise : list of K - 1 arrays (n_k, n_k+1)
        Cost of going from candidate i of step k to candidate j of step k + 1.
    """
    unary = [np.asarray(u, dtype=float) for u in unary]
    pairwise = [np.asarray(p, dtype=float) for p in pairwise]
    k_steps = len(unary)
    if k_steps == 0 or len(pairwise) != k_steps - 1:
        raise ValueError(f"{k_steps} steps need {max(k_steps - 1, 0)} pairwise matrices, got {len(pairwise)}")
    fwd, back = [unary[0]], []
    for k, p in enumerate(pairwise):
        s = fwd[-1][:, None] + p                                  # (n_k, n_k+1)
        arg = np.argmin(s, axis=0)
        back.append(arg)
        fwd.append(s[arg, np.arange(s.shape[1])] + unary[k + 1])
    bwd = [np.zeros_like(unary[-1])]
    for k in range(k_steps - 2, -1, -1):
        bwd.insert(0, np.min(pairwise[k] + (unary[k + 1] + bwd[0])[None, :], axis=1))
    last = int(np.argmin(fwd[-1]))
    path = [last]
    for arg in reversed(back):
        path.insert(0, int(arg[path[0]]))
    return ViterbiResult(path=tuple(path), cost=float(fwd[-1][last]),
                         through=[f + b for f, b in zip(fwd, bwd)])


def plan_cost(path, unary, pairwise) -> float:
    """C(x) of one plan (candidate index per step)."""
    c = sum(float(unary[k][i]) for k, i in enumerate(path))
    return c + sum(float(pairwise[k][i, j]) for k, (i, j) in enumerate(itertools.pairwise(path)))


def brute_force(unary, pairwise) -> tuple[tuple, float]:
    """(path, cost) of the cheapest plan by enumerating every combination (for tests)."""
    best, best_c = None, np.inf
    for path in itertools.product(*(range(len(u)) for u in unary)):
        c = plan_cost(path, unary, pairwise)
        if c < best_c:
            best, best_c = path, c
    return tuple(best), float(best_c)


# --------------------------------------------------------------------------- candidates

def _resolve(token: str, by_name: dict, where: str, chords_source: str) -> list[ChordPosition]:
    """Positions a progression token may use: all of a chord name, or the one of ``NAME@K``."""
    if token in by_name:
        return list(by_name[token])
    name, sep, k = token.rpartition("@")
    if sep and name in by_name and k.isdigit():
        hit = [p for p in by_name[name] if p.index == int(k)]
        if hit:
            return hit
        raise InputError(f"chord {name!r} has no position {k} (it has {len(by_name[name])})",
                         path=chords_source, field=where,
                         fix=f"use {name} or {name}@0 .. {name}@{len(by_name[name]) - 1}")
    close = [n for n in by_name if n.lower().startswith(token[:1].lower())][:8]
    raise InputError(f"chord {token!r} is not in the chord library", path=chords_source, field=where,
                     fix=f"use a chord the library has, e.g. {', '.join(close) or 'C, G, Am'}")


def candidates(progression: Progression, library: list[ChordPosition],
               chords_source: str = "builtin") -> dict:
    """Token -> the library positions it may use, for every distinct chord of ``progression``."""
    by_name: dict = {}
    for p in library:
        by_name.setdefault(p.name, []).append(p)
    out: dict = {}
    for k, item in enumerate(progression.items):
        if item.chord not in out:
            out[item.chord] = _resolve(item.chord, by_name, f"--progression chord {k + 1}", chords_source)
    return out


def _candidate_doc(entry: dict, weights: dict) -> dict:
    d = {"id": entry["id"], "status": entry["status"], "frets": entry["frets"], "fingers": entry["fingers"]}
    if entry.get("message"):
        d["message"] = entry["message"]
    if "energy_terms" in entry:
        d.update(energy=float(entry["energy"]), shape=shape_terms(entry))
        if entry["status"] == "ok":
            d["shape_cost"] = shape_cost(entry, weights)
    return d


class VoicingResult(NamedTuple):
    """What :func:`plan_voicings` made.

    Attributes
    ----------
    doc : dict
        The plan document (``data_schema/voicing_plan.schema.json``).
    table : dict
        The pose table of every position considered (``vpcalib animate --table`` reads it).
    steps : list of list of str
        Candidate ids per step, in the order of ``unary``'s entries.
    unary, pairwise : lists of arrays
        The costs the dynamic programme minimised.
    viterbi : ViterbiResult
    """

    doc: dict
    table: dict
    steps: list
    unary: list
    pairwise: list
    viterbi: ViterbiResult


def reachable_steps(progression: Progression, library: list[ChordPosition], params: EnergyParams,
                    hand: HandGeometry | None = None, neck: NeckGeometry | None = None, *,
                    solver: LevenbergMarquardt | None = None,
                    tip_tolerance_mm: float = TIP_TOLERANCE_MM, chords_source: str = "builtin",
                    params_source: str = "paper", progress=None) -> tuple[dict, dict, list]:
    """(candidates per token, pose table of them all, reachable candidate ids per step).

    The table is solved at ``params`` (one batched call); a step's candidates
    are its token's positions with status ``ok``. Raises InputError naming a
    chord the library lacks, or one whose every position is unreachable or
    invalid (with the reasons).
    """
    solver = LevenbergMarquardt() if solver is None else solver
    cand = candidates(progression, library, chords_source)
    positions = list({p.id: p for ps in cand.values() for p in ps}.values())
    table = build_table(positions, params, hand, neck, solver, tip_tolerance_mm=tip_tolerance_mm,
                        source=chords_source, params_source=params_source, progress=progress)
    entries = {e["id"]: e for e in table["positions"]}
    ok_of: dict = {}
    for k, item in enumerate(progression.items):
        tok = item.chord
        if tok in ok_of:
            continue
        ok = [p.id for p in cand[tok] if entries[p.id]["status"] == "ok"]
        if not ok:
            why = "; ".join(f"{p.id}: {entries[p.id]['status']}, {entries[p.id].get('message') or '?'}"
                            for p in cand[tok])
            raise InputError(f"chord {tok!r} has no position this player can reach ({why})",
                             path=chords_source, field=f"--progression chord {k + 1}",
                             fix="pick another chord or position, or raise --tolerance-mm")
        ok_of[tok] = ok
    return cand, table, [ok_of[i.chord] for i in progression.items]


def plan_voicings(progression: Progression, library: list[ChordPosition], params: EnergyParams,
                  hand: HandGeometry | None = None, neck: NeckGeometry | None = None,
                  config: VoicingConfig | None = None, *, solver: LevenbergMarquardt | None = None,
                  tip_tolerance_mm: float = TIP_TOLERANCE_MM, chords_source: str = "builtin",
                  params_source: str = "paper", progress=None) -> VoicingResult:
    """The cheapest voicing of ``progression`` for a player (module doc).

    Raises InputError naming a chord the library lacks, or one whose every
    position is unreachable or invalid for this player (with the reasons).
    """
    config = VoicingConfig() if config is None else config
    w = config.weights
    cand, table, steps = reachable_steps(progression, library, params, hand, neck, solver=solver,
                                         tip_tolerance_mm=tip_tolerance_mm, chords_source=chords_source,
                                         params_source=params_source, progress=progress)
    entries = {e["id"]: e for e in table["positions"]}
    unary = [np.array([shape_cost(entries[c], w) for c in s]) for s in steps]
    pairs = [(i, j) for a, b in itertools.pairwise(steps) for i in a for j in b]
    feats = pair_table(pairs, entries, params, config)
    items = progression.items
    pairwise = [np.array([[change_cost(feats[(i, j)], items[k].change_s, w) for j in steps[k + 1]]
                          for i in steps[k]]) for k in range(len(steps) - 1)]
    vit = viterbi(unary, pairwise)
    doc = plan_document(progression, table, cand, steps, unary, pairwise, vit, feats, config,
                        chords_source=chords_source, params_source=params_source)
    return VoicingResult(doc=doc, table=table, steps=steps, unary=unary, pairwise=pairwise, viterbi=vit)


def plan_document(progression: Progression, table: dict, cand: dict, steps: list, unary: list,
                  pairwise: list, vit: ViterbiResult, feats: dict, config: VoicingConfig, *,
                  chords_source: str = "builtin", params_source: str = "paper") -> dict:
    """The plan as a JSON-ready dict (``data_schema/voicing_plan.schema.json``)."""
    entries = {e["id"]: e for e in table["positions"]}
    items = progression.items
    out_steps = []
    for k, item in enumerate(items):
        i = vit.path[k]
        cid = steps[k][i]
        e = entries[cid]
        st = {"index": k, "chord": item.chord, "position": cid, "duration_s": item.duration_s,
              "change_s": item.change_s, "frets": e["frets"], "fingers": e["fingers"],
              "shape_cost": float(unary[k][i]), "energy": float(e["energy"]), "shape": shape_terms(e),
              "plan_cost_through": float(vit.through[k][i]), "n_candidates": len(steps[k]),
              "change_to_next": None, "runner_up": None}
        if k + 1 < len(items):
            j = vit.path[k + 1]
            f = feats[(cid, steps[k + 1][j])]
            st["change_to_next"] = {
                "to": steps[k + 1][j], "cost": float(pairwise[k][i, j]), "travel": f["travel"],
                "peak_speed_per_s": f["speed"] / item.change_s, "peak_energy_f": f["peak_energy_f"],
                "energy_rise": f["energy_rise"], "palm_mm": f["palm_mm"], "pivots": f["pivots"],
                "guides": f["guides"], "lifted": f["lifted"]}
        if len(steps[k]) > 1:
            th = np.array(vit.through[k], dtype=float)
            th[i] = np.inf
            r = int(np.argmin(th))
            st["runner_up"] = {"position": steps[k][r], "plan_cost": float(th[r]),
                               "extra_cost": max(float(th[r] - vit.cost), 0.0), "shape_cost": float(unary[k][r])}
        out_steps.append(st)
    shape_total = float(sum(s["shape_cost"] for s in out_steps))
    chords = []
    for tok, ps in cand.items():
        chords.append({"chord": tok, "candidates": [_candidate_doc(entries[p.id], config.weights) for p in ps]})
    return {
        "format": "vpcalib.voicing_plan", "version": 1, "vpcalib_version": __version__,
        "chords_source": str(chords_source), "params_source": str(params_source),
        "config": config.to_json(),
        "total_cost": float(vit.cost), "shape_cost": shape_total, "change_cost": float(vit.cost) - shape_total,
        "progression": progression.to_json()["chords"],
        "positions": [s["position"] for s in out_steps],
        "steps": out_steps,
        "chords": chords,
    }


def progression_from_plan(plan: dict, progression: Progression | None = None,
                          path: str = "<plan>") -> Progression:
    """The plan's progression with each chord replaced by its chosen position id.

    With ``progression`` (e.g. from ``--progression``), its timing is used
    instead of the plan's; its chords must be the plan's, in order.
    """
    steps = plan["steps"]
    if progression is None:
        return Progression(items=tuple(ProgressionItem(chord=s["position"], duration_s=float(s["duration_s"]),
                                                       change_s=float(s["change_s"])) for s in steps))
    if len(progression.items) != len(steps):
        raise InputError(f"the progression has {len(progression.items)} chords, the plan {len(steps)}",
                         path=path, field="$.steps", fix="drop --progression to use the plan's, or re-plan")
    items = []
    for k, (it, s) in enumerate(zip(progression.items, steps)):
        if it.chord not in (s["chord"], s["position"]):
            raise InputError(f"chord {k + 1} of the progression is {it.chord!r}, the plan's is {s['chord']!r}",
                             path=path, field=f"$.steps[{k}]", fix="use the progression the plan was made for")
        items.append(ProgressionItem(chord=s["position"], duration_s=it.duration_s, change_s=it.change_s))
    return Progression(items=tuple(items))


def format_plan(doc: dict, out_path: str | None = None, max_lines: int = 16) -> str:
    """A few readable lines about a plan."""
    steps = doc["steps"]
    lines = [f"{len(steps)} chords: {' '.join(doc['positions'])}",
             f"cost {doc['total_cost']:.2f} (shapes {doc['shape_cost']:.2f}, changes {doc['change_cost']:.2f})"]
    if len(steps) <= max_lines:
        lines.append("  #   chord     position  shape   change  runner-up (extra)")
        for s in steps:
            ch = s["change_to_next"]
            ru = s["runner_up"]
            lines.append(f"  {s['index'] + 1:<3d} {s['chord']:9s} {s['position']:9s} {s['shape_cost']:6.2f} "
                         f"{(ch['cost'] if ch else 0.0):7.2f}  "
                         + (f"{ru['position']} (+{ru['extra_cost']:.2f})" if ru else "-"))
    if out_path:
        lines.append(f"wrote {out_path}")
    return "\n".join(lines)


__all__ = [
    "ViterbiResult",
    "VoicingResult",
    "brute_force",
    "candidates",
    "format_plan",
    "plan_cost",
    "plan_document",
    "plan_voicings",
    "progression_from_plan",
    "reachable_steps",
    "viterbi",
]
