"""Motion between chords: the paper's Hermite animator (eqs. 4-6, DESIGN §3).

From chord shape A₀ (t = 0) to A₁ (t = 1), with ``t`` the fraction of the
change's duration::

    A(t) = [t³ t² t 1] · M · [A₀; A₁; V₀; V₁]
    V₀ = −φ₀ ∇E_f(A₀) + ψ₀ (A₁ − A₀)
    V₁ = +φ₁ ∇E_f(A₁) + ψ₁ (A₁ − A₀)

M is the standard cubic Hermite basis (:data:`HERMITE_M`). **The seed paper
prints M's third row as "0 0 1 1"; that is a typo** (it would make
A′(0) = V₀ + V₁); vpcalib uses the corrected row "0 0 1 0" of DESIGN §3, so
that A(0) = A₀, A(1) = A₁, A′(0) = V₀, A′(1) = V₁. ∇E_f is the core's
autodiff gradient (:func:`vpcalib.core.energy.grad_energy_f`).

Staying in the box. −φ₀ ∇E_f(A₀) can point out of [0, 1]ⁿ, and then the
cubic may leave the range of motion. vpcalib limits the end velocities per
degree of freedom (:func:`limit_velocities`): a component whose cubic stays
in [0, 1] (checked exactly from the roots of A′) keeps the paper's
velocities; a component whose cubic would leave gets them clipped by the
Bézier convex-hull rule: a cubic Hermite segment equals the Bézier curve
with control points b₀ = A₀, b₁ = A₀ + V₀/3, b₂ = A₁ − V₁/3, b₃ = A₁, and a
Bézier curve lies in the convex hull of its control points, so clipping V₀
and V₁ such that b₁, b₂ lie in [0, 1] keeps that component's whole path in
[0, 1] — for every t, still one C¹ cubic meeting its (limited) end
velocities. Only velocity components pointing out of the box are clipped
(like a projected gradient at an active bound).

The palm pose moves with the same spline family: Hermite with
V₀ = ψ₀ (P₁ − P₀), V₁ = ψ₁ (P₁ − P₀) (no E_f term: the palm has no finger
energy), i.e. P(t) = P₀ + s(t) (P₁ − P₀) with the scalar ease s(t) (for the
paper preset s = 1 − (1 − t)³, monotone). Position and rotation vector are
interpolated component-wise; both chords' rotation vectors are small
(< 1 rad), where this is close to the geodesic.

Progressions. A progression is a list of (chord, duration in seconds); each
chord is first held and, during the last ``change_s`` seconds of its slot,
the hand moves to the next chord, which it reaches exactly when that chord's
slot begins (the hand arrives on the beat). The last chord is held to the end.
Frames are computed as one batch over time (jitted; :func:`poses_at`).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, fields
from functools import partial
from typing import NamedTuple

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.energy import energy_f, grad_energy_f
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, forward_kinematics
from vpcalib.core.io import read_json, validate
from vpcalib.core.params import EnergyParams

#: Cubic Hermite basis, rows multiplying [t³, t², t, 1], columns [A₀, A₁, V₀, V₁].
#: Third row corrected from the seed's misprinted "0 0 1 1" (see module doc).
HERMITE_M = np.array([
    [2.0, -2.0, 1.0, 1.0],
    [-3.0, 3.0, -2.0, -1.0],
    [0.0, 0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0, 0.0],
])
#: Default duration of a chord change, s (the paper's fig. 4 shows four
#: in-between frames; 0.25 s is that at 20 fps), capped at half a chord's slot.
DEFAULT_CHANGE_S = 0.25


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MotionParams:
    """Velocity weights of paper eqs. 5-6 (dimensionless, per unit of t).

    Attributes
    ----------
    phi0, phi1 : float
        Weight of ∇E_f at the start / end shape (φ₀ relaxes the hand on the way).
    psi0, psi1 : float
        Weight of (A₁ − A₀) in the start / end velocity (the ease).
    """

    phi0: float = 0.02
    phi1: float = 0.0
    psi0: float = 3.0
    psi1: float = 0.0

    def to_json(self) -> dict:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_json(cls, d: dict, *, path: str = "<motion>", where: str = "$") -> "MotionParams":
        out = {}
        for f in fields(cls):
            v = d.get(f.name, f.default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                # a negative weight reverses the ease or the relaxation: not the paper's motion
                raise InputError(f"{f.name} must be a finite number >= 0, got {v!r}", path=path,
                                 field=f"{where}.{f.name}")
            out[f.name] = float(v)
        return cls(**out)


def paper_motion() -> MotionParams:
    """The seed's §4 preset: φ₀ = 0.02, φ₁ = 0, ψ₀ = 3.0, ψ₁ = 0."""
    return MotionParams(phi0=0.02, phi1=0.0, psi0=3.0, psi1=0.0)


# --------------------------------------------------------------------------- spline

def hermite_coefficients(p0, p1, v0, v1) -> jax.Array:
    """Power-basis coefficients M [p0; p1; v0; v1], shape (4, *p0.shape).

    Row 0 multiplies t³, row 3 multiplies 1.
    """
    g = jnp.stack([jnp.asarray(p0), jnp.asarray(p1), jnp.asarray(v0), jnp.asarray(v1)])
    return jnp.tensordot(jnp.asarray(HERMITE_M), g, axes=1)


def _basis(t):
    t = jnp.asarray(t, dtype=float)
    return jnp.stack([t ** 3, t ** 2, t, jnp.ones_like(t)], axis=-1)


def _dbasis(t):
    t = jnp.asarray(t, dtype=float)
    return jnp.stack([3.0 * t ** 2, 2.0 * t, jnp.ones_like(t), jnp.zeros_like(t)], axis=-1)


def evaluate(coef: jax.Array, t) -> jax.Array:
    """A(t) = [t³ t² t 1] · coef for scalar or (n,) ``t``; shape t.shape + coef.shape[1:]."""
    return jnp.tensordot(_basis(t), coef, axes=1)


def evaluate_derivative(coef: jax.Array, t) -> jax.Array:
    """A′(t) = [3t² 2t 1 0] · coef (derivative with respect to t)."""
    return jnp.tensordot(_dbasis(t), coef, axes=1)


def hermite(t, p0, p1, v0, v1) -> jax.Array:
    """Paper eq. 4 with the corrected basis: the cubic through p0, p1 with end velocities v0, v1."""
    return evaluate(hermite_coefficients(p0, p1, v0, v1), t)


def end_velocities(a0: jax.Array, a1: jax.Array, params: EnergyParams,
                   motion: MotionParams) -> tuple[jax.Array, jax.Array]:
    """(V₀, V₁) of paper eqs. 5-6, each (5, 4), per unit of t; ∇E_f by autodiff."""
    d = a1 - a0
    v0 = -motion.phi0 * grad_energy_f(a0, params) + motion.psi0 * d
    v1 = motion.phi1 * grad_energy_f(a1, params) + motion.psi1 * d
    return v0, v1


def cubic_range(p0, p1, v0, v1) -> tuple[jax.Array, jax.Array]:
    """Exact (min, max) over t in [0, 1] of the Hermite cubic, element-wise.

    Extremes are at t = 0, 1 or where A'(t) = 0 (roots of a quadratic).
    """
    c3, c2, c1, _ = hermite_coefficients(p0, p1, v0, v1)
    qa, qb, qc = 3.0 * c3, 2.0 * c2, c1
    disc = qb * qb - 4.0 * qa * qc
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    lin = jnp.abs(qa) < 1e-14
    safe_a = jnp.where(lin, 1.0, qa)
    safe_b = jnp.where(jnp.abs(qb) < 1e-300, 1.0, qb)
    r1 = jnp.where(lin, -qc / safe_b, (-qb - sq) / (2.0 * safe_a))
    r2 = jnp.where(lin, -qc / safe_b, (-qb + sq) / (2.0 * safe_a))
    ok = (disc >= 0) | lin

    def at(t):
        return ((c3 * t + c2) * t + c1) * t + p0

    vals = [jnp.asarray(p0, dtype=float), jnp.asarray(p1, dtype=float)]
    lo = jnp.minimum(vals[0], vals[1])
    hi = jnp.maximum(vals[0], vals[1])
    for r in (r1, r2):
        inside = ok & (r > 0) & (r < 1)
        v = at(jnp.clip(r, 0.0, 1.0))
        lo = jnp.where(inside, jnp.minimum(lo, v), lo)
        hi = jnp.where(inside, jnp.maximum(hi, v), hi)
    return lo, hi


def limit_velocities(p0, p1, v0, v1, lo=0.0, hi=1.0) -> tuple[jax.Array, jax.Array]:
    """End velocities for which the Hermite path from p0 to p1 stays in [lo, hi].

    Element-wise: where the path with (v0, v1) already stays in the box
    (checked exactly, :func:`cubic_range`) the velocities are returned
    unchanged; elsewhere they are clipped by the Bézier convex-hull rule
    (module doc), b₁ = p0 + v0/3 and b₂ = p1 − v1/3 in [lo, hi], which
    guarantees the box. p0, p1 must be in [lo, hi].
    """
    rmin, rmax = cubic_range(p0, p1, v0, v1)
    inside = (rmin >= lo) & (rmax <= hi)
    c0 = jnp.clip(v0, 3.0 * (lo - p0), 3.0 * (hi - p0))
    c1 = jnp.clip(v1, 3.0 * (p1 - hi), 3.0 * (p1 - lo))
    return jnp.where(inside, v0, c0), jnp.where(inside, v1, c1)


class Transition(NamedTuple):
    """One chord change as power-basis coefficients (see :func:`evaluate`).

    Attributes
    ----------
    coef_a : (4, 5, 4) array
        Coefficients of the normalised angles A(t).
    coef_palm : (4, 6) array
        Coefficients of the palm pose (wrist mm, rotation vector rad).
    v0, v1 : (5, 4) array
        The end velocities actually used (after :func:`limit_velocities`).
    """

    coef_a: jax.Array
    coef_palm: jax.Array
    v0: jax.Array
    v1: jax.Array


def transition(a0, a1, palm0, palm1, params: EnergyParams, motion: MotionParams,
               bounded: bool = True) -> Transition:
    """The change from (a0, palm0) to (a1, palm1): paper eqs. 4-6 for the angles,
    the same spline family with ψ only for the palm (module doc).

    ``bounded=False`` skips :func:`limit_velocities` (then the path may leave
    [0, 1]; for comparison only).
    """
    a0, a1 = jnp.asarray(a0, dtype=float), jnp.asarray(a1, dtype=float)
    palm0, palm1 = jnp.asarray(palm0, dtype=float), jnp.asarray(palm1, dtype=float)
    v0, v1 = end_velocities(a0, a1, params, motion)
    if bounded:
        v0, v1 = limit_velocities(a0, a1, v0, v1)
    dp = palm1 - palm0
    return Transition(coef_a=hermite_coefficients(a0, a1, v0, v1),
                      coef_palm=hermite_coefficients(palm0, palm1, motion.psi0 * dp, motion.psi1 * dp),
                      v0=v0, v1=v1)


def transition_from_state(a0, a1, palm0, palm1, v0, palm_v0, params: EnergyParams,
                          motion: MotionParams, bounded: bool = True) -> Transition:
    """A change that starts in motion: from (a0, palm0) moving with (v0, palm_v0) to (a1, palm1).

    The live system retargets a change that is still under way (a new chord
    arrives mid-transition): the new segment starts from the current pose
    *and velocity*, so the path stays C¹ across the switch. ``v0`` (5, 4)
    and ``palm_v0`` (6,) are per unit of the *new* segment's t (velocity per
    second times the new duration). The end velocity is paper eq. 6 as in
    :func:`transition`; with ``bounded`` both are passed through
    :func:`limit_velocities`, which leaves a component unchanged unless its
    path would leave [0, 1] (then the start velocity is clipped, the one
    case where velocity is not continuous).
    """
    a0, a1 = jnp.asarray(a0, dtype=float), jnp.asarray(a1, dtype=float)
    palm0, palm1 = jnp.asarray(palm0, dtype=float), jnp.asarray(palm1, dtype=float)
    v0 = jnp.asarray(v0, dtype=float)
    _, v1 = end_velocities(a0, a1, params, motion)
    if bounded:
        v0, v1 = limit_velocities(a0, a1, v0, v1)
    dp = palm1 - palm0
    return Transition(coef_a=hermite_coefficients(a0, a1, v0, v1),
                      coef_palm=hermite_coefficients(palm0, palm1, jnp.asarray(palm_v0, dtype=float),
                                                     motion.psi1 * dp),
                      v0=v0, v1=v1)


def straight_line(t, a0, a1) -> jax.Array:
    """(1 − t) a0 + t a1, for comparison with the spline; t scalar or (n,)."""
    t = jnp.asarray(t, dtype=float)[..., None, None]
    return (1.0 - t) * a0 + t * a1


# ----------------------------------------------------------------------- progressions

@dataclass(frozen=True)
class ProgressionItem:
    """One chord of a progression.

    Attributes
    ----------
    chord : str
        Position id in the pose table (``"C"``, ``"F@1"``).
    duration_s : float
        Length of the chord's slot, s (> 0).
    change_s : float
        The last ``change_s`` seconds of the slot are the change to the next
        chord (0 < change_s <= duration_s); hold time = duration_s - change_s.
    """

    chord: str
    duration_s: float
    change_s: float

    @property
    def hold_s(self) -> float:
        return self.duration_s - self.change_s


@dataclass(frozen=True)
class Progression:
    """A chord progression: items in order (at least one)."""

    items: tuple

    @property
    def duration_s(self) -> float:
        return float(sum(i.duration_s for i in self.items))

    @property
    def chords(self) -> tuple:
        return tuple(i.chord for i in self.items)

    def to_json(self) -> dict:
        return {"format": "vpcalib.progression", "version": 1,
                "chords": [{"chord": i.chord, "duration_s": i.duration_s, "change_s": i.change_s}
                           for i in self.items]}


#: Limits of a progression, so that a typo cannot ask for days of motion or
#: allocate without end (issue 21): chords in it, seconds one chord lasts,
#: seconds in all, and frames of an animation.
MAX_CHORDS = 1000
MAX_CHORD_S = 60.0
MAX_PROGRESSION_S = 600.0
MAX_FRAMES = 150_000


def _checked_progression(items: list, field: str, path) -> Progression:
    if len(items) > MAX_CHORDS:
        raise InputError(f"{len(items)} chords; at most {MAX_CHORDS} are animated or planned at once",
                         path=path, field=field, fix="split the progression into parts")
    total = sum(i.duration_s for i in items)
    if total > MAX_PROGRESSION_S:
        raise InputError(f"lasts {total:g} s; at most {MAX_PROGRESSION_S:g} s", path=path, field=field,
                         fix="split the progression into parts")
    return Progression(items=tuple(items))


def _item(chord: str, duration_s, change_s, default_change_s: float, where: str, path) -> ProgressionItem:
    if not chord:
        raise InputError("empty chord name", path=path, field=where, fix="write NAME:SECONDS, e.g. C:1")
    try:
        d = float(duration_s)
    except (TypeError, ValueError):
        raise InputError(f"duration of {chord!r} is not a number: {duration_s!r}", path=path, field=where,
                         fix="write NAME:SECONDS, e.g. C:1") from None
    if not (math.isfinite(d) and 0 < d <= MAX_CHORD_S):
        raise InputError(f"duration of {chord!r} must be > 0 s and <= {MAX_CHORD_S:g} s, got {duration_s!r}",
                         path=path, field=where)
    if change_s is None:
        c = min(default_change_s, 0.5 * d)
    else:
        try:
            c = float(change_s)
        except (TypeError, ValueError):
            raise InputError(f"change time of {chord!r} is not a number: {change_s!r}", path=path,
                             field=where) from None
        if not (math.isfinite(c) and 0 < c <= d):
            raise InputError(f"change time of {chord!r} must be in (0, {d:g}] s, got {change_s!r}",
                             path=path, field=where, fix="the change happens inside the chord's slot")
    return ProgressionItem(chord=chord, duration_s=d, change_s=c)


_TOKEN = re.compile(r"^([^:\s]+):([^:\s]+)(?::([^:\s]+))?$")


def parse_progression(text: str, default_change_s: float = DEFAULT_CHANGE_S) -> Progression:
    """Parse ``"C:1 G:1 Am:1 F:2"``: NAME:SECONDS[:CHANGE_SECONDS], space or comma separated.

    Raises InputError naming the bad token.
    """
    tokens = [t for t in re.split(r"[\s,]+", text.strip()) if t]
    if not tokens:
        raise InputError("the progression is empty", field="--progression", fix='e.g. "C:1 G:1 Am:1 F:2"')
    items = []
    for k, tok in enumerate(tokens):
        m = _TOKEN.match(tok)
        if not m:
            raise InputError(f"cannot read {tok!r} (token {k + 1})", field="--progression",
                             fix='write NAME:SECONDS or NAME:SECONDS:CHANGE, e.g. "C:1 G:1:0.3"')
        items.append(_item(m.group(1), m.group(2), m.group(3), default_change_s,
                           f"--progression token {k + 1}", None))
    return _checked_progression(items, "--progression", None)


def progression_from_json(doc: dict, path: str = "<progression>") -> Progression:
    """Build from a parsed progression JSON (data_schema/progression.schema.json)."""

    validate(doc, "progression", path=path)
    dflt = float(doc.get("default_change_s", DEFAULT_CHANGE_S))
    items = [_item(c["chord"], c["duration_s"], c.get("change_s"), dflt, f"$.chords[{k}]", path)
             for k, c in enumerate(doc["chords"])]
    return _checked_progression(items, "$.chords", path)


def load_progression(source: str | os.PathLike) -> Progression:
    """A progression from a JSON file (``*.json``) or the text form."""
    s = str(source)
    if s.endswith(".json"):
        return progression_from_json(read_json(s, "progression"), path=s)
    return parse_progression(s)


# ------------------------------------------------------------------------ pose tables

class TablePoses(NamedTuple):
    """The chord shapes a progression needs, in progression order.

    Attributes
    ----------
    a : (K, 5, 4) array
        Normalised angles per progression item.
    palm : (K, 6) array
        Palm pose per item: wrist position (mm, neck frame), rotation vector (rad).
    hand : HandGeometry
    params : EnergyParams
    """

    a: np.ndarray
    palm: np.ndarray
    hand: HandGeometry
    params: EnergyParams


def poses_from_table(table: dict, chords, path: str = "<table>") -> TablePoses:
    """Look up each chord id in a pose table (the core's output).

    Positions marked ``unreachable`` are used as solved (their shape is the
    energy minimum even if a fingertip misses). Raises InputError naming the
    first chord that is missing or has no pose (status ``invalid``).
    """
    by_id = {e["id"]: e for e in table.get("positions", [])}
    a, palm = [], []
    for c in chords:
        e = by_id.get(c)
        if e is None:
            have = ", ".join(list(by_id)[:12]) + (" ..." if len(by_id) > 12 else "")
            raise InputError(f"chord {c!r} is not in the pose table", path=path, field="$.positions",
                             fix=f"use one of: {have}; or add it with vpcalib table --select")
        if e.get("status") == "invalid" or "a" not in e:
            raise InputError(f"chord {c!r} has no pose in the table ({e.get('message', 'invalid')})",
                             path=path, field=f"$.positions[id={c}]", fix="pick another position of it")
        a.append(np.asarray(e["a"], dtype=float))
        palm.append(np.concatenate([e["palm"]["position_mm"], e["palm"]["rotvec_rad"]]).astype(float))
    return TablePoses(a=np.stack(a), palm=np.stack(palm),
                      hand=HandGeometry.from_json(table["hand"]),
                      params=EnergyParams.from_json(table["params"], path=path, where="$.params"))


# ------------------------------------------------------------------------------ plans

@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MotionPlan:
    """A progression turned into per-slot spline coefficients (a pytree).

    Slot k holds chord k, then changes to chord k + 1 from ``change_start_s[k]``
    for ``change_s[k]`` seconds. The last slot is a constant spline.

    Attributes
    ----------
    slot_start_s : (K,) array
        Start of each chord's slot, s.
    change_start_s, change_s : (K,) arrays
        Start and length of each change, s.
    coef_a : (K, 4, 5, 4) array
    coef_palm : (K, 4, 6) array
    duration_s : () array
    """

    slot_start_s: jax.Array
    change_start_s: jax.Array
    change_s: jax.Array
    coef_a: jax.Array
    coef_palm: jax.Array
    duration_s: jax.Array


def _stacked_transitions(a, palm, params, motion, bounded=True):
    return jax.vmap(transition, in_axes=(0, 0, 0, 0, None, None, None))(
        a[:-1], a[1:], palm[:-1], palm[1:], params, motion, bounded)


_stacked_transitions_jit = jax.jit(_stacked_transitions, static_argnums=(4,))


def plan_progression(progression: Progression, poses: TablePoses,
                     motion: MotionParams | None = None, bounded: bool = True) -> MotionPlan:
    """Spline coefficients for every chord change of ``progression``.

    ``poses`` comes from :func:`poses_from_table` with ``progression.chords``.
    """
    motion = paper_motion() if motion is None else motion
    items = progression.items
    a = jnp.asarray(poses.a)
    palm = jnp.asarray(poses.palm)
    # The last slot "changes" to itself: constant coefficients, never entered.
    a_next = jnp.concatenate([a, a[-1:]])
    palm_next = jnp.concatenate([palm, palm[-1:]])
    tr = _stacked_transitions_jit(a_next, palm_next, poses.params, motion, bounded)
    zero_v = jnp.zeros_like(a[-1])
    last_a = hermite_coefficients(a[-1], a[-1], zero_v, zero_v)
    last_p = hermite_coefficients(palm[-1], palm[-1], jnp.zeros(6), jnp.zeros(6))
    coef_a = jnp.concatenate([tr.coef_a[:-1], last_a[None]])
    coef_palm = jnp.concatenate([tr.coef_palm[:-1], last_p[None]])
    dur = np.array([i.duration_s for i in items])
    starts = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
    total = float(dur.sum())
    change = np.array([i.change_s for i in items])
    change_start = starts + dur - change
    change[-1], change_start[-1] = 1.0, np.inf  # last chord: held to the end
    return MotionPlan(slot_start_s=jnp.asarray(starts), change_start_s=jnp.asarray(change_start),
                      change_s=jnp.asarray(change), coef_a=coef_a, coef_palm=coef_palm,
                      duration_s=jnp.asarray(total))


class Frames(NamedTuple):
    """Poses at frame times (leading axis n = frames).

    Attributes
    ----------
    t_s : (n,) times, s.
    a : (n, 5, 4) normalised angles in [0, 1].
    palm : (n, 6) palm pose (wrist mm, rotation vector rad).
    slot : (n,) int, index of the progression item whose slot holds t.
    chord : (n,) int, index of the current chord (holding) or the target (changing).
    changing : (n,) bool, whether the hand is in a change.
    u : (n,) fraction of the change done (0 while holding).
    landmarks_mm : (n, 21, 3) or None, neck frame, MediaPipe order.
    energy_f : (n,) or None, E_f(a) of paper eq. 1.
    """

    t_s: jax.Array
    a: jax.Array
    palm: jax.Array
    slot: jax.Array
    chord: jax.Array
    changing: jax.Array
    u: jax.Array
    landmarks_mm: jax.Array | None = None
    energy_f: jax.Array | None = None


def _frame(plan: MotionPlan, t):
    """One frame at time ``t`` (scalar): the reference form, vmapped for unsorted times."""
    k = jnp.clip(jnp.searchsorted(plan.slot_start_s, t, side="right") - 1, 0, plan.slot_start_s.shape[0] - 1)
    u = jnp.clip((t - plan.change_start_s[k]) / plan.change_s[k], 0.0, 1.0)
    b = _basis(u)
    a = jnp.tensordot(b, plan.coef_a[k], axes=1)
    # Rounding guard only: the bounded spline is in [0, 1] exactly (module
    # doc); float rounding can leave it 1e-16 outside.
    a = jnp.clip(a, 0.0, 1.0)
    palm = b @ plan.coef_palm[k]
    changing = t >= plan.change_start_s[k]
    return a, palm, k, k + changing.astype(k.dtype), changing, u


def _slots_sorted(plan: MotionPlan, t):
    # Slot of each of the ascending times t (n,): scatter a 1 at the first
    # frame of every slot and take the running sum -- O(n + K log n), much
    # cheaper than a binary search per frame.
    pos = jnp.searchsorted(t, plan.slot_start_s, side="left")
    k = jnp.cumsum(jnp.zeros(t.shape[0], jnp.int32).at[pos].add(1, mode="drop")) - 1
    return jnp.clip(k, 0, plan.slot_start_s.shape[0] - 1)


def _horner(c, u):
    uu = u.reshape(u.shape + (1,) * (c.ndim - 2))
    return ((c[:, 0] * uu + c[:, 1]) * uu + c[:, 2]) * uu + c[:, 3]


@partial(jax.jit, static_argnames=("sorted_times",))
def poses_at(plan: MotionPlan, t_s: jax.Array, sorted_times: bool = True):
    """(a, palm, slot, chord, changing, u) at times ``t_s`` (n,), one batched call.

    With ``sorted_times`` (ascending ``t_s``, as frames are) slots are found
    for all frames at once and the cubic is evaluated by Horner's rule on the
    gathered coefficients (angles and palm gathered separately, which keeps
    XLA's fusions memory-friendly); otherwise :func:`_frame` is vmapped over
    time. Both give the same numbers (tested).
    """
    if not sorted_times:
        return jax.vmap(_frame, in_axes=(None, 0))(plan, t_s)
    k = _slots_sorted(plan, t_s)
    cs = plan.change_start_s[k]
    u = jnp.clip((t_s - cs) / plan.change_s[k], 0.0, 1.0)
    n_slots = plan.coef_a.shape[0]
    a = jnp.clip(_horner(plan.coef_a.reshape(n_slots, 4, -1)[k], u), 0.0, 1.0)  # rounding guard, see _frame
    palm = _horner(plan.coef_palm[k], u)
    changing = t_s >= cs
    return a.reshape(-1, 5, 4), palm, k, k + changing.astype(k.dtype), changing, u


@jax.jit
def _landmarks_energy(a, palm, hand: HandGeometry, params: EnergyParams):
    lm = jax.vmap(forward_kinematics, in_axes=(0, 0, None))(a, palm, hand)
    ef = jax.vmap(energy_f, in_axes=(0, None))(a, params)
    return lm, ef


def frame_times(duration_s: float, fps: float) -> np.ndarray:
    """Frame times k / fps, k = 0 .. round(duration_s * fps) - 1."""
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be > 0, got {fps!r}", field="--fps")
    n = int(round(duration_s * fps))
    if n < 1:
        raise InputError(f"the progression ({duration_s:g} s) is shorter than one frame at {fps:g} fps",
                         field="--fps")
    return np.arange(n) / float(fps)


def generate_frames(plan: MotionPlan, fps: float, poses: TablePoses | None = None) -> Frames:
    """All frames of a plan at ``fps``; with ``poses`` also landmarks and E_f."""
    t = jnp.asarray(frame_times(float(plan.duration_s), fps))
    a, palm, slot, chord, changing, u = poses_at(plan, t)
    lm = ef = None
    if poses is not None:
        lm, ef = _landmarks_energy(a, palm, poses.hand, poses.params)
    return Frames(t_s=t, a=a, palm=palm, slot=slot, chord=chord, changing=changing, u=u,
                  landmarks_mm=lm, energy_f=ef)


def animate_progression(table: dict, progression: Progression, fps: float,
                        motion: MotionParams | None = None, table_path: str = "<table>") -> tuple:
    """Pose table + progression -> (Frames with landmarks and E_f, TablePoses, MotionPlan).

    Raises InputError for a progression :func:`check_frames` refuses at ``fps``, or a chord the
    table does not hold (:func:`poses_from_table`).
    """
    check_frames(progression, fps)
    poses = poses_from_table(table, progression.chords, path=table_path)
    plan = plan_progression(progression, poses, motion)
    return generate_frames(plan, fps, poses), poses, plan


def check_frames(progression: Progression, fps: float) -> None:
    """Refuse a progression that cannot be animated at ``fps`` (InputError): a frame rate that is
    not finite and > 0, more than :data:`MAX_FRAMES` frames, or a chord that lasts under one
    frame (never shown). :func:`animate_progression` runs it; ``vpcalib report`` runs it on its
    ``--progression`` before it draws anything."""
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"frame rate {fps!r} must be finite and > 0", field="fps")
    n = progression.duration_s * fps
    if n > MAX_FRAMES:
        raise InputError(f"{progression.duration_s:g} s at {fps:g} fps is {n:.3g} frames; at most {MAX_FRAMES}",
                         field="fps", fix="a lower frame rate or a shorter progression")
    short = next((i for i in progression.items if i.duration_s * fps < 1.0), None)
    if short is not None:
        # a chord shorter than a frame is never shown: the animation would skip it without a word
        raise InputError(f"chord {short.chord!r} lasts {short.duration_s:g} s, under one frame at {fps:g} fps: "
                         "it would never be shown", field="--progression",
                         fix=f"give each chord at least {1.0 / fps:.3g} s, or a higher --fps")


def frames_to_json(frames: Frames, progression: Progression, fps: float,
                   motion: MotionParams, table_source: str = "", hand: HandGeometry | None = None) -> dict:
    """The frames file (data_schema/frames.schema.json) as a JSON-ready dict.

    ``hand`` (the table's) is written as ``"hand"`` so that exporters can
    turn ``a`` into joint angles and bone lengths without the table.
    """
    names = progression.chords
    a = np.asarray(frames.a).round(9)
    palm = np.asarray(frames.palm)
    lm = np.asarray(frames.landmarks_mm).round(6)
    ef = np.asarray(frames.energy_f)
    out = []
    for k in range(a.shape[0]):
        out.append({
            "t": float(np.asarray(frames.t_s)[k]),
            "chord": names[int(frames.chord[k])],
            "phase": "change" if bool(frames.changing[k]) else "hold",
            "u": float(np.asarray(frames.u)[k]),
            "a": a[k].tolist(),
            "palm": {"position_mm": palm[k, :3].round(6).tolist(), "rotvec_rad": palm[k, 3:].round(9).tolist()},
            "landmarks_mm": lm[k].tolist(),
            "energy_f": float(ef[k]),
        })
    return {"format": "vpcalib.frames", "version": 1, "fps": float(fps),
            "duration_s": progression.duration_s, "n_frames": len(out),
            "table_source": str(table_source), "motion": motion.to_json(),
            "progression": progression.to_json()["chords"],
            "layout": {"a": "finger x DOF as in the pose table", "landmarks": "MediaPipe 21-point order, "
                       "neck frame, mm", "chord": "current chord while holding, target chord while changing"},
            **({} if hand is None else {"hand": hand.to_json()}),
            "frames": out}


def load_table(path: str | os.PathLike) -> dict:
    """Read and validate a pose table file."""

    return read_json(path, "pose_table")


__all__ = ["HERMITE_M", "DEFAULT_CHANGE_S", "MotionParams", "paper_motion", "hermite_coefficients",
           "evaluate", "evaluate_derivative", "hermite", "end_velocities", "cubic_range", "limit_velocities",
           "Transition", "transition", "transition_from_state", "straight_line", "ProgressionItem", "Progression",
           "parse_progression", "progression_from_json", "load_progression", "TablePoses",
           "poses_from_table", "MotionPlan", "plan_progression", "Frames", "poses_at", "frame_times",
           "check_frames", "generate_frames", "animate_progression", "frames_to_json", "load_table", "MAX_CHORDS",
           "MAX_CHORD_S", "MAX_PROGRESSION_S", "MAX_FRAMES"]
