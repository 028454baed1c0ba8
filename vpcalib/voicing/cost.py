"""What a voicing costs: the shape at its energy minimum and the change to the next one.

A *candidate* is one position of a chord (``"C"``, ``"C@1"``) that the player
can reach: the core's pose table (:func:`vpcalib.core.table.build_table`) has
solved its energy minimum with status ``ok``. Its **shape cost** is the
weighted energy at that minimum, term by term::

    shape = w_energy_f E_f + w_press E_p + w_barre E_barre + w_palm_prior E_palm

A *change* from candidate i to another candidate j is the paper's Hermite motion
(:func:`vpcalib.motion.animate.transition`, eqs. 4-6, velocities kept in the
range of motion), sampled at ``samples`` equally spaced t in [0, 1]. Its
**transition cost** is::

    change = w_travel     * joint travel      (arc length of A(t), normalised angles)
           + w_speed      * peak joint speed  (max_t |A'(t)| / change_s, 1/s)
           + w_energy_rise* energy rise       (max_t E_f(A(t)) - max(E_f(A0), E_f(A1)), >= 0)
           + w_palm_mm    * palm travel       (path length of the wrist along the neck, mm)
           + w_lift       * fingers lifted    (fingers of the new shape that cannot stay on
                                               their string)

A finger *stays on a string* when it presses the same string in both shapes:
at the same fret (a **pivot**, a held common tone) or at another fret (a
**guide** finger that slides). Every other pressing finger of the new shape
is lifted and placed anew. Playing the same position again costs nothing
(the hand holds it).

All candidate pairs of a progression are computed in one batched, jitted call
(:func:`transition_features`, ``jax.vmap`` over pairs, padded to a few
compiled sizes by :mod:`vpcalib.core.batch`). Weights, their defaults and
units: :data:`DEFAULT_WEIGHTS`, ``docs/voicing.md``; they are overridden by a
small JSON config (``data_schema/voicing_config.schema.json``).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import bucket_size, chunk_starts, pad_array
from vpcalib.core.energy import energy_f
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.params import EnergyParams
from vpcalib.motion.animate import MotionParams, evaluate, evaluate_derivative, paper_motion, transition

#: Default weights of the cost (module doc; units in ``docs/voicing.md``).
#: Shape terms are energies (dimensionless, as E is); the change terms are
#: scaled so that a typical easy change (an open chord to another open chord:
#: joint travel ~1, peak speed ~10 /s, palm travel ~20 mm, two fingers placed)
#: costs about as much as the E_f difference between an open chord and its
#: barre form (~40), and a jump of 12 frets (~250 mm) about as much again.
DEFAULT_WEIGHTS = {
    "energy_f": 1.0,        # per unit of E_f at the shape's minimum
    "press": 1.0,           # per unit of E_p (fingertips off their targets)
    "barre": 1.0,           # per unit of E_barre
    "palm_prior": 0.0,      # per unit of E_palm (the palm-placement prior; off by default)
    "travel": 10.0,         # per unit of normalised joint-path length
    "speed": 0.5,           # per 1/s of peak normalised joint speed
    "energy_rise": 1.0,     # per unit of E_f rise along the path above both ends
    "palm_mm": 0.15,        # per mm of wrist travel along the neck
    "lift": 3.0,            # per finger that has to be lifted and placed anew
}
#: Default number of points at which a change's path is sampled (t = 0 .. 1).
DEFAULT_SAMPLES = 33
#: Pairs are computed in batches padded to TRANSITION_QUANTUM * 2**k.
TRANSITION_QUANTUM = 64
#: With one parameter set per pair (posterior draws), at most this many pairs a call.
TRANSITION_CHUNK = 4096


@dataclass(frozen=True)
class VoicingConfig:
    """Weights of the cost, path samples and the motion model.

    Attributes
    ----------
    weights : dict of str to float
        Every key of :data:`DEFAULT_WEIGHTS`, each >= 0.
    samples : int
        Points t_k = k / (samples - 1) at which a change's path is evaluated (>= 3).
    motion : MotionParams
        Velocity weights of the Hermite motion (paper eqs. 5-6).
    """

    weights: dict = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    samples: int = DEFAULT_SAMPLES
    motion: MotionParams = field(default_factory=paper_motion)

    def to_json(self) -> dict:
        return {"format": "vpcalib.voicing_config", "version": 1,
                "weights": {k: float(self.weights[k]) for k in DEFAULT_WEIGHTS},
                "samples": int(self.samples), "motion": self.motion.to_json()}

    @classmethod
    def from_json(cls, doc: dict, *, path: str = "<voicing config>") -> VoicingConfig:
        """Defaults overridden by whatever ``doc`` gives (every key optional)."""
        if not isinstance(doc, dict):
            raise InputError("expected a JSON object", path=path, field="$")
        w = dict(DEFAULT_WEIGHTS)
        for k, v in (doc.get("weights") or {}).items():
            if k not in DEFAULT_WEIGHTS:
                raise InputError(f"unknown weight {k!r}", path=path, field=f"$.weights.{k}",
                                 fix=f"use any of {', '.join(DEFAULT_WEIGHTS)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise InputError(f"weight {k} must be a finite number >= 0, got {v!r}", path=path,
                                 field=f"$.weights.{k}")
            w[k] = float(v)
        samples = doc.get("samples", DEFAULT_SAMPLES)
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 3:
            raise InputError(f"samples must be an integer >= 3, got {samples!r}", path=path, field="$.samples")
        motion = MotionParams.from_json(doc.get("motion") or paper_motion().to_json(), path=path,
                                        where="$.motion")
        return cls(weights=w, samples=samples, motion=motion)


def load_config(source: str | os.PathLike | None) -> VoicingConfig:
    """The default config (``None``) or one read from a JSON file (validated)."""
    if source is None:
        return VoicingConfig()
    return VoicingConfig.from_json(read_json(source, "voicing_config"), path=str(source))


# --------------------------------------------------------------------------- shapes

#: Shape terms: weight name -> key in the pose table's ``energy_terms``.
SHAPE_TERMS = {"energy_f": "finger", "press": "tip", "barre": "barre", "palm_prior": "palm"}


def shape_terms(entry: dict) -> dict:
    """A solved pose-table entry's energy at its minimum, per term (E_f, E_p, E_barre, E_palm)."""
    t = entry["energy_terms"]
    return {w: float(t[k]) for w, k in SHAPE_TERMS.items()}


def shape_cost(entry: dict, weights: dict) -> float:
    """Weighted energy of a candidate at its minimum (module doc)."""
    return float(sum(weights[w] * v for w, v in shape_terms(entry).items()))


def shape_breakdown(entry: dict, weights: dict) -> dict:
    """Weighted shape-cost terms of a solved entry (they sum to :func:`shape_cost`)."""
    return {w: float(weights[w] * v) for w, v in shape_terms(entry).items()}


def score_table(table: dict, weights: dict | None = None) -> dict:
    """Give every ``ok`` position of a pose table its shape difficulty, in place.

    Each such entry gets ``score``: ``shape_cost`` (as the voicing costs the
    shape), ``shape`` (E_f, E_p, E_barre, E_palm at the minimum), ``weighted``
    (the weighted terms, which sum to ``shape_cost``), and ``rank_in_chord``
    (1 = easiest of the positions of its chord name that are ``ok``) of
    ``n_in_chord``. The weights (default :data:`DEFAULT_WEIGHTS`) are recorded
    in ``table["score_config"]``. Returns chord name -> entries, easiest first.
    """
    weights = dict(DEFAULT_WEIGHTS) if weights is None else weights
    by_name: dict = {}
    for e in table["positions"]:
        if e.get("status") != "ok":
            e.pop("score", None)
            continue
        e["score"] = {"shape_cost": shape_cost(e, weights), "shape": shape_terms(e),
                      "weighted": shape_breakdown(e, weights)}
        by_name.setdefault(e["name"], []).append(e)
    for ents in by_name.values():
        ents.sort(key=lambda e: (e["score"]["shape_cost"], e["position"]))
        for r, e in enumerate(ents):
            e["score"].update(rank_in_chord=r + 1, n_in_chord=len(ents))
    table["score_config"] = {"weights": {k: float(weights[k]) for k in SHAPE_TERMS},
                             "shape_cost": "sum of weights[t] * term t at the energy minimum (docs/voicing.md)"}
    return by_name


def format_scores(ranked: dict, few: int = 2, max_chords: int = 12) -> str:
    """Per chord name its easiest and hardest ``few`` positions (from :func:`score_table`).

    At most ``max_chords`` chords, those with several positions first; then the
    easiest and hardest overall.
    """
    if not ranked:
        return "no position is ok: nothing to score"
    lines = [(f"shape difficulty (docs/voicing.md) of {sum(map(len, ranked.values()))} positions "
              f"of {len(ranked)} chords:")]

    def one(e):
        s = e["score"]
        main = max(s["weighted"], key=s["weighted"].get)
        return f"{e['id']} {s['shape_cost']:.1f} ({main} {s['weighted'][main]:.1f})"

    # chords with a choice first (stable: library order within each group)
    shown = sorted(ranked.items(), key=lambda kv: len(kv[1]) < 2)[:max_chords]
    for name, ents in shown:
        easy = ents[:min(few, (len(ents) + 1) // 2)]
        hard = [e for e in ents[::-1][:few] if e not in easy]
        lines.append(f"  {name:8s} easiest: {', '.join(one(e) for e in easy)}"
                     + (f"; hardest: {', '.join(one(e) for e in hard)}" if hard else ""))
    if len(ranked) > max_chords:
        allp = sorted((e for ents in ranked.values() for e in ents), key=lambda e: e["score"]["shape_cost"])
        lines.append(f"  (+{len(ranked) - max_chords} more chords; every score is in the table)")
        lines.append(f"  easiest overall: {', '.join(one(e) for e in allp[:few + 1])}")
        lines.append(f"  hardest overall: {', '.join(one(e) for e in allp[::-1][:few + 1])}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- fingers

def finger_places(entry: dict) -> dict:
    """Finger 1..4 -> set of (string 6..1, fret) it presses, from ``frets``/``fingers``."""
    out: dict = {}
    for s, (fr, fi) in enumerate(zip(entry["frets"], entry["fingers"])):
        if fi > 0 and fr > 0:
            out.setdefault(int(fi), set()).add((6 - s, int(fr)))
    return out


class FingerChange(NamedTuple):
    """Which fingers of the new shape stay on a string (module doc).

    Attributes
    ----------
    pivots : tuple of int
        Fingers on the same string and fret in both shapes (held common tones).
    guides : tuple of int
        Fingers on the same string at another fret (they slide).
    lifted : tuple of int
        The new shape's other pressing fingers.
    """

    pivots: tuple
    guides: tuple
    lifted: tuple


def finger_change(a: dict, b: dict) -> FingerChange:
    """Pivot, guide and lifted fingers of the change from entry ``a`` to entry ``b``."""
    pa, pb = finger_places(a), finger_places(b)
    piv, gui, lif = [], [], []
    for f in sorted(pb):
        here = pa.get(f, set())
        if here & pb[f]:
            piv.append(f)
        elif {s for s, _ in here} & {s for s, _ in pb[f]}:
            gui.append(f)
        else:
            lif.append(f)
    return FingerChange(tuple(piv), tuple(gui), tuple(lif))


# --------------------------------------------------------------------------- changes

class TransitionFeatures(NamedTuple):
    """Per pair of shapes (leading axis = pairs), from the sampled Hermite path.

    Attributes
    ----------
    travel : joint travel, arc length of A(t) in normalised angles.
    speed : peak |A'(t)| per unit t (divide by the change's duration for 1/s).
    peak_energy_f : max_t E_f(A(t)).
    energy_rise : peak_energy_f - max(E_f(A0), E_f(A1)), >= 0.
    palm_mm : path length of the wrist along the neck (x), mm.
    """

    travel: np.ndarray
    speed: np.ndarray
    peak_energy_f: np.ndarray
    energy_rise: np.ndarray
    palm_mm: np.ndarray


def _pair_features(a0, a1, palm0, palm1, params: EnergyParams, motion: MotionParams, t):
    tr = transition(a0, a1, palm0, palm1, params, motion)
    a = jnp.clip(evaluate(tr.coef_a, t), 0.0, 1.0)                       # (S, 5, 4)
    da = evaluate_derivative(tr.coef_a, t)
    travel = jnp.sum(jnp.sqrt(jnp.sum((a[1:] - a[:-1]) ** 2, axis=(1, 2))))
    speed = jnp.max(jnp.sqrt(jnp.sum(da * da, axis=(1, 2))))
    ef = jax.vmap(energy_f, in_axes=(0, None))(a, params)
    peak = jnp.max(ef)
    rise = jnp.maximum(peak - jnp.maximum(ef[0], ef[-1]), 0.0)
    x = evaluate(tr.coef_palm, t)[:, 0]
    palm = jnp.sum(jnp.abs(x[1:] - x[:-1]))
    return travel, speed, peak, rise, palm


_features_batch = jax.jit(jax.vmap(_pair_features, in_axes=(0, 0, 0, 0, None, None, None)))
_features_batch_params = jax.jit(jax.vmap(_pair_features, in_axes=(0, 0, 0, 0, 0, None, None)))


def transition_features(a0, a1, palm0, palm1, params: EnergyParams, motion: MotionParams,
                        samples: int = DEFAULT_SAMPLES, *, params_batched: bool = False) -> TransitionFeatures:
    """Features of the changes a0[p] -> a1[p] (p pairs; a (p, 5, 4), palm (p, 6)), one batched call.

    The batch is padded to :data:`TRANSITION_QUANTUM` times a power of two so
    that progressions of any length reuse a few compiled programs. With
    ``params_batched`` every leaf of ``params`` has the same leading axis p
    (one parameter set per pair, e.g. a posterior draw; :mod:`vpcalib.voicing.expected`);
    such batches are cut into chunks of at most :data:`TRANSITION_CHUNK`.
    """
    a0, a1 = np.asarray(a0, dtype=float), np.asarray(a1, dtype=float)
    palm0, palm1 = np.asarray(palm0, dtype=float), np.asarray(palm1, dtype=float)
    n = a0.shape[0]
    if n == 0:
        z = np.zeros(0)
        return TransitionFeatures(z, z, z, z, z)
    t = jnp.linspace(0.0, 1.0, int(samples))
    if not params_batched:
        size = bucket_size(n, TRANSITION_QUANTUM)
        out = _features_batch(*(jnp.asarray(pad_array(x, size)) for x in (a0, a1, palm0, palm1)),
                              params, motion, t)
        return TransitionFeatures(*(np.asarray(v)[:n] for v in out))
    size = bucket_size(n, TRANSITION_QUANTUM, TRANSITION_CHUNK)
    parts = []
    for s in chunk_starts(n, size):
        idx = pad_array(np.arange(s, min(s + size, n)), size)
        p = jax.tree_util.tree_map(lambda x, idx=idx: jnp.asarray(x)[idx], params)
        out = _features_batch_params(*(jnp.asarray(x[idx]) for x in (a0, a1, palm0, palm1)), p, motion, t)
        parts.append([np.asarray(v)[:min(size, n - s)] for v in out])
    return TransitionFeatures(*(np.concatenate(v) for v in zip(*parts)))


def change_cost(feat: dict, change_s: float, weights: dict) -> float:
    """Transition cost (module doc) of one change from its features (:func:`pair_table` rows)."""
    return float(weights["travel"] * feat["travel"] + weights["speed"] * feat["speed"] / change_s
                 + weights["energy_rise"] * feat["energy_rise"] + weights["palm_mm"] * feat["palm_mm"]
                 + weights["lift"] * len(feat["lifted"]))


def pose_of(entry: dict) -> tuple[np.ndarray, np.ndarray]:
    """(a (5, 4), palm (6,)) of a solved pose-table entry."""
    return (np.asarray(entry["a"], dtype=float),
            np.concatenate([entry["palm"]["position_mm"], entry["palm"]["rotvec_rad"]]).astype(float))


def pair_table(pairs, entries: dict, params: EnergyParams, config: VoicingConfig) -> dict:
    """Features of every (from id, to id) pair in ``pairs``: one batched call.

    Returns ``{(i, j): {"travel", "speed", "peak_energy_f", "energy_rise",
    "palm_mm", "pivots", "guides", "lifted"}}`` (speed per unit t).
    """
    pairs = list(dict.fromkeys(pairs))
    if not pairs:
        return {}
    # (identical pairs are computed too, and overwritten below: one batch shape)
    p0 = [pose_of(entries[i]) for i, _ in pairs]
    p1 = [pose_of(entries[j]) for _, j in pairs]
    f = transition_features(np.stack([p[0] for p in p0]), np.stack([p[0] for p in p1]),
                            np.stack([p[1] for p in p0]), np.stack([p[1] for p in p1]),
                            params, config.motion, config.samples)
    out = {}
    for k, (i, j) in enumerate(pairs):
        fc = finger_change(entries[i], entries[j])
        if i == j:
            # The same position again: the hand holds it (the animator's φ₀
            # term would still relax it on the way; a player does not).
            out[(i, j)] = {"travel": 0.0, "speed": 0.0, "peak_energy_f": float(entries[i]["energy_f"]),
                           "energy_rise": 0.0, "palm_mm": 0.0, "pivots": list(fc.pivots), "guides": [],
                           "lifted": []}
            continue
        out[(i, j)] = {"travel": float(f.travel[k]), "speed": float(f.speed[k]),
                       "peak_energy_f": float(f.peak_energy_f[k]), "energy_rise": float(f.energy_rise[k]),
                       "palm_mm": float(f.palm_mm[k]), "pivots": list(fc.pivots), "guides": list(fc.guides),
                       "lifted": list(fc.lifted)}
    return out


__all__ = [
    "DEFAULT_SAMPLES",
    "DEFAULT_WEIGHTS",
    "SHAPE_TERMS",
    "TRANSITION_CHUNK",
    "TRANSITION_QUANTUM",
    "FingerChange",
    "TransitionFeatures",
    "VoicingConfig",
    "change_cost",
    "finger_change",
    "finger_places",
    "format_scores",
    "load_config",
    "pair_table",
    "pose_of",
    "score_table",
    "shape_breakdown",
    "shape_cost",
    "shape_terms",
    "transition_features",
]
