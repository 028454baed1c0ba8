"""Planning with a posterior: the expected cost over θ draws and how often each choice wins.

With M posterior draws of the player's parameters (an
:class:`~vpcalib.core.params.EnergyParams` pytree whose leaves have a
leading draw axis, e.g. ``jax.vmap(problem.unpack)(theta)``; :func:`params_at`),
every candidate position of the progression is solved at every draw
(:func:`vpcalib.core.solve.minimize_batch` with ``params_batched=True``, the
C x M problems flattened into a few compiled calls) and every candidate
change is costed at every draw (:func:`vpcalib.voicing.cost.transition_features`
with ``params_batched=True``, pairs x draws flattened). That gives per draw m
the cost tables unary_m, pairwise_m of :mod:`vpcalib.voicing.plan`.

* The **plan** minimises the *expected* total cost E_m[C(x)]. C is a sum of
  table entries, so E_m[C(x)] = C(x) under the mean tables and the plan is
  the Viterbi plan of the mean tables, exact.
* For each step and candidate, the **win fraction** is the share of draws
  whose own Viterbi plan plays that candidate at that step (per step the
  fractions sum to 1).

Candidates are the positions reachable (pose-table status ``ok``) at the
``central`` parameters (the posterior median); the pose table written beside
the plan is at those parameters too. A draw at which some candidate's solve
or change is not finite is left out of the expectation and the win counts
(``posterior.n_draws_used``).
"""
from __future__ import annotations

import itertools
from collections import Counter
from typing import NamedTuple

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import bucket_size, chunk_starts, pad_array
from vpcalib.core.chords import ChordPosition, analyse, stack_targets
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, hand_from_length
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import LevenbergMarquardt, minimize_batch
from vpcalib.core.table import TIP_TOLERANCE_MM
from vpcalib.motion.animate import Progression
from vpcalib.voicing.cost import SHAPE_TERMS, VoicingConfig, finger_change, transition_features
from vpcalib.voicing.plan import ViterbiResult, plan_cost, plan_document, reachable_steps, viterbi

#: Default number of posterior draws a plan is costed at.
DEFAULT_DRAWS = 32
#: Candidate x draw solves per compiled call, at most; padded to
#: DRAW_QUANTUM * 2**k (the sizes the posterior-predictive table uses, so the
#: compilation cache serves both).
DRAW_CHUNK = 256
DRAW_QUANTUM = 16
#: Energy terms of the solver's EnergyTerms, in the order of SHAPE_TERMS.
_TERM_FIELDS = tuple(SHAPE_TERMS.values())       # finger, tip, barre, palm
_FEATURES = ("travel", "speed", "peak_energy_f", "energy_rise", "palm_mm")


def params_at(unpack, theta) -> EnergyParams:
    """EnergyParams with a leading draw axis from θ draws (M, P) and a θ -> EnergyParams map."""
    return jax.vmap(unpack)(jnp.asarray(np.asarray(theta, dtype=float)))


def stack_params(params_list) -> EnergyParams:
    """EnergyParams with a leading draw axis from a list of EnergyParams (e.g. hand-made draws)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *params_list)


def n_draws(params_draws: EnergyParams) -> int:
    """M, the leading axis of a batched EnergyParams."""
    return int(np.shape(jax.tree_util.tree_leaves(params_draws)[0])[0])


class DrawSolutions(NamedTuple):
    """Inner minima of C positions at M draws.

    Attributes
    ----------
    terms : (C, M, 4) ndarray   E_f, E_p, E_barre, E_palm (order of SHAPE_TERMS)
    energy : (C, M) ndarray
    a : (C, M, 5, 4) ndarray
    palm : (C, M, 6) ndarray
    worst_tip_mm : (C, M) ndarray   largest pressing-fingertip error
    finite : (C, M) bool
    """

    terms: np.ndarray
    energy: np.ndarray
    a: np.ndarray
    palm: np.ndarray
    worst_tip_mm: np.ndarray
    finite: np.ndarray


def solve_at_draws(positions: list[ChordPosition], params_draws: EnergyParams, hand: HandGeometry,
                   neck: NeckGeometry, solver: LevenbergMarquardt | None = None) -> DrawSolutions:
    """Solve every (valid) position at every draw: C x M problems in chunks of :data:`DRAW_CHUNK`."""
    solver = LevenbergMarquardt() if solver is None else solver
    ans = [analyse(p, neck) for p in positions]
    bad = [a.position.id for a in ans if a.targets is None]
    if bad:
        raise ValueError(f"positions without targets cannot be solved: {bad}")
    m, c = n_draws(params_draws), len(ans)
    tg = stack_targets([a.targets for a in ans])
    press = np.stack([np.asarray(a.targets.press) > 0 for a in ans])             # (C, 5)
    c_idx, m_idx = np.repeat(np.arange(c), m), np.tile(np.arange(m), c)          # k = c * M + m
    n = c * m
    size = bucket_size(n, DRAW_QUANTUM, DRAW_CHUNK)
    parts = []
    for s in chunk_starts(n, size):
        k = min(size, n - s)
        ci, mi = pad_array(c_idx[s:s + k], size), pad_array(m_idx[s:s + k], size)
        p = jax.tree_util.tree_map(lambda x, mi=mi: jnp.asarray(x)[mi], params_draws)
        t = jax.tree_util.tree_map(lambda x, ci=ci: x[ci], tg)
        sol = minimize_batch(p, t, hand, solver, params_batched=True)
        parts.append({"terms": np.stack([np.asarray(getattr(sol.terms, f))[:k] for f in _TERM_FIELDS], -1),
                      "energy": np.asarray(sol.energy)[:k], "a": np.asarray(sol.a)[:k],
                      "palm": np.asarray(sol.palm)[:k], "tip": np.asarray(sol.tip_error_mm)[:k],
                      "y": np.asarray(sol.y)[:k]})
    cat = {key: np.concatenate([q[key] for q in parts]) for key in parts[0]}
    tip = cat["tip"].reshape(c, m, 5)
    worst = np.where(press[:, None, :], tip, 0.0).max(-1)
    finite = (np.all(np.isfinite(cat["y"]), -1) & np.isfinite(cat["energy"])).reshape(c, m)
    return DrawSolutions(terms=cat["terms"].reshape(c, m, 4), energy=cat["energy"].reshape(c, m),
                         a=cat["a"].reshape(c, m, 5, 4), palm=cat["palm"].reshape(c, m, 6),
                         worst_tip_mm=worst, finite=finite)


class PosteriorVoicingResult(NamedTuple):
    """What :func:`plan_voicings_posterior` made.

    Attributes
    ----------
    doc : dict
        The plan document, with its ``posterior`` parts (voicing_plan schema).
    table : dict
        The pose table at the central parameters.
    steps : list of list of str
        Candidate ids per step.
    unary, pairwise : lists of arrays
        The mean cost tables (what the plan minimises).
    unary_draws, pairwise_draws : lists of arrays
        Per draw: (n_k, M) and (n_k, n_k+1, M), the draws used only.
    viterbi : ViterbiResult
        Of the mean tables.
    draw_paths : list of tuple
        Each used draw's own Viterbi plan (candidate index per step).
    win_fraction : list of (n_k,) arrays
    """

    doc: dict
    table: dict
    steps: list
    unary: list
    pairwise: list
    unary_draws: list
    pairwise_draws: list
    viterbi: ViterbiResult
    draw_paths: list
    win_fraction: list


def plan_voicings_posterior(progression: Progression, library: list[ChordPosition],
                            params_draws: EnergyParams, central: EnergyParams,
                            hand: HandGeometry | None = None, neck: NeckGeometry | None = None,
                            config: VoicingConfig | None = None, *,
                            solver: LevenbergMarquardt | None = None,
                            tip_tolerance_mm: float = TIP_TOLERANCE_MM, chords_source: str = "builtin",
                            params_source: str = "posterior", posterior_info: dict | None = None,
                            progress=None) -> PosteriorVoicingResult:
    """The voicing of ``progression`` with the least expected cost over the draws (module doc).

    Parameters
    ----------
    params_draws : EnergyParams
        Leaves with a leading draw axis M (:func:`params_at`, :func:`stack_params`).
    central : EnergyParams
        Parameters of the pose table and of the candidate sets (the posterior median).
    posterior_info : dict, optional
        Merged into the document's ``posterior`` (e.g. source, calibration, convergence).
    """
    config = VoicingConfig() if config is None else config
    solver = LevenbergMarquardt() if solver is None else solver
    w = config.weights
    hand = hand_from_length() if hand is None else hand
    neck = NeckGeometry() if neck is None else neck
    cand, table, steps = reachable_steps(progression, library, central, hand, neck, solver=solver,
                                         tip_tolerance_mm=tip_tolerance_mm, chords_source=chords_source,
                                         params_source=params_source, progress=progress)
    entries = {e["id"]: e for e in table["positions"]}
    pos_of = {p.id: p for ps in cand.values() for p in ps}
    ids = list(dict.fromkeys(c for s in steps for c in s))
    row = {cid: r for r, cid in enumerate(ids)}
    m_all = n_draws(params_draws)
    sol = solve_at_draws([pos_of[c] for c in ids], params_draws, hand, neck, solver)

    wvec = np.array([w[k] for k in SHAPE_TERMS])
    shape_draws = sol.terms @ wvec                                                 # (C, M)
    # changes: every distinct pair of different positions, at every draw
    pairs = list(dict.fromkeys((i, j) for a, b in itertools.pairwise(steps) for i in a for j in b if i != j))
    feat = {key: np.zeros((len(pairs), m_all)) for key in _FEATURES}
    if pairs:
        pi = np.repeat([row[i] for i, _ in pairs], m_all)
        pj = np.repeat([row[j] for _, j in pairs], m_all)
        mi = np.tile(np.arange(m_all), len(pairs))
        f = transition_features(sol.a[pi, mi], sol.a[pj, mi], sol.palm[pi, mi], sol.palm[pj, mi],
                                jax.tree_util.tree_map(lambda x: jnp.asarray(x)[mi], params_draws),
                                config.motion, config.samples, params_batched=True)
        for key in _FEATURES:
            feat[key] = np.asarray(getattr(f, key)).reshape(len(pairs), m_all)
    pair_row = {p: r for r, p in enumerate(pairs)}
    fingers = {p: finger_change(entries[p[0]], entries[p[1]]) for p in pairs}
    items = progression.items

    def change_draws(i, j, change_s):
        if i == j:                      # the same position again: held, free (docs/voicing.md)
            return np.zeros(m_all)
        r = pair_row[(i, j)]
        return (w["travel"] * feat["travel"][r] + w["speed"] * feat["speed"][r] / change_s
                + w["energy_rise"] * feat["energy_rise"][r] + w["palm_mm"] * feat["palm_mm"][r]
                + w["lift"] * len(fingers[(i, j)].lifted))

    unary_d = [shape_draws[[row[c] for c in s]] for s in steps]                   # (n_k, M)
    pair_d = [np.stack([np.stack([change_draws(i, j, items[k].change_s) for j in steps[k + 1]])
                        for i in steps[k]]) for k in range(len(steps) - 1)]       # (n_k, n_k+1, M)
    used = sol.finite[[row[c] for c in ids]].all(0)
    for u in unary_d:
        used &= np.isfinite(u).all(0)
    for p in pair_d:
        used &= np.isfinite(p).all((0, 1))
    if not used.any():
        raise InputError(f"no posterior draw gives finite costs for every candidate ({m_all} tried)",
                         path=params_source, field="draws",
                         fix="check the posterior (vpcalib summarize) or plan with its calibration.json")
    unary_d = [u[:, used] for u in unary_d]
    pair_d = [p[:, :, used] for p in pair_d]
    m_used = int(used.sum())
    unary = [u.mean(-1) for u in unary_d]
    pairwise = [p.mean(-1) for p in pair_d]
    vit = viterbi(unary, pairwise)

    draw_paths = [viterbi([u[:, m] for u in unary_d], [p[:, :, m] for p in pair_d]).path
                  for m in range(m_used)]
    win = [np.bincount([dp[k] for dp in draw_paths], minlength=len(s)) / m_used
           for k, s in enumerate(steps)]
    plan_draw_cost = np.array([plan_cost(vit.path, [u[:, m] for u in unary_d], [p[:, :, m] for p in pair_d])
                               for m in range(m_used)])

    # The document: mean tables and mean change features; shapes per term at their mean.
    feats = {}
    for a, b in itertools.pairwise(steps):
        for i in a:
            for j in b:
                fc = finger_change(entries[i], entries[j])
                if i == j:
                    feats[(i, j)] = {"travel": 0.0, "speed": 0.0, "energy_rise": 0.0, "palm_mm": 0.0,
                                     "peak_energy_f": float(sol.terms[row[i], used, 0].mean()),
                                     "pivots": list(fc.pivots), "guides": [], "lifted": []}
                    continue
                r = pair_row[(i, j)]
                feats[(i, j)] = {**{key: float(feat[key][r, used].mean()) for key in _FEATURES},
                                 "pivots": list(fc.pivots), "guides": list(fc.guides), "lifted": list(fc.lifted)}
    doc = plan_document(progression, table, cand, steps, unary, pairwise, vit, feats, config,
                        chords_source=chords_source, params_source=params_source)
    terms_mean = sol.terms[:, used].mean(1)                                       # (C, 4)
    for k, st in enumerate(doc["steps"]):
        r = row[st["position"]]
        st["energy"] = float(sol.energy[r, used].mean())
        st["shape"] = {name: float(terms_mean[r, q]) for q, name in enumerate(SHAPE_TERMS)}
        st["posterior"] = {
            "shape_cost_sd": float(np.std(unary_d[k][vit.path[k]], ddof=1)) if m_used > 1 else 0.0,
            "candidates": [
                {"position": c, "win_fraction": float(win[k][i]), "expected_shape_cost": float(unary[k][i]),
                 "shape_cost_sd": float(np.std(unary_d[k][i], ddof=1)) if m_used > 1 else 0.0,
                 "expected_plan_cost_through": float(vit.through[k][i]),
                 "draws_reachable": float(np.mean(sol.worst_tip_mm[row[c], used] <= tip_tolerance_mm))}
                for i, c in enumerate(steps[k])]}
    modal, modal_n = Counter(draw_paths).most_common(1)[0]
    doc["posterior"] = {
        **(posterior_info or {}),
        "source": str((posterior_info or {}).get("source", params_source)),
        "n_draws": m_all, "n_draws_used": m_used,
        "central": "posterior median of each parameter (pose table, candidate sets, chords)",
        "objective": "expected total cost over the draws (Viterbi on the mean cost tables)",
        "expected_total_cost": float(vit.cost),
        "total_cost_sd": float(np.std(plan_draw_cost, ddof=1)) if m_used > 1 else 0.0,
        "plan_win_fraction": float(np.mean([dp == vit.path for dp in draw_paths])),
        "modal_plan": {"positions": [steps[k][i] for k, i in enumerate(modal)],
                       "fraction": modal_n / m_used},
    }
    return PosteriorVoicingResult(doc=doc, table=table, steps=steps, unary=unary, pairwise=pairwise,
                                  unary_draws=unary_d, pairwise_draws=pair_d, viterbi=vit,
                                  draw_paths=draw_paths, win_fraction=win)


def format_posterior(doc: dict) -> str:
    """A few lines on how sure a posterior plan is (after :func:`vpcalib.voicing.plan.format_plan`)."""
    post = doc["posterior"]
    lines = [(f"posterior: {post['n_draws_used']}/{post['n_draws']} draws; expected cost "
              f"{post['expected_total_cost']:.2f} ± {post['total_cost_sd']:.2f}; this plan is the best one "
              f"in {100 * post['plan_win_fraction']:.0f} % of draws")]
    for s in doc["steps"][:16]:
        wins = sorted(s["posterior"]["candidates"], key=lambda c: -c["win_fraction"])
        lines.append(f"  {s['index'] + 1:<3d} {s['chord']:9s} "
                     + ", ".join(f"{c['position']} {100 * c['win_fraction']:.0f} %" for c in wins))
    return "\n".join(lines)


__all__ = [
    "DEFAULT_DRAWS",
    "DRAW_CHUNK",
    "DRAW_QUANTUM",
    "DrawSolutions",
    "PosteriorVoicingResult",
    "format_posterior",
    "n_draws",
    "params_at",
    "plan_voicings_posterior",
    "solve_at_draws",
    "stack_params",
]
