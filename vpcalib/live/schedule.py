"""The live motion: the paper's Hermite change, retargeted as chords arrive.

Pure and clock-free (times are plain seconds on any monotonic clock), so it
is tested without sockets. State: one Hermite segment from time ``t0_s``
lasting ``duration_s`` towards a chord of the table; before ``t0_s`` +
``duration_s`` the hand is changing, after it holds the chord.

:meth:`LiveMotion.change_to` starts a new segment *now* that arrives at the
new chord at the requested time:

* from rest (the last change is over) it is exactly the animator's change,
  :func:`vpcalib.motion.animate.transition` (paper eqs. 4-6);
* mid-transition it starts from the current pose and velocity,
  :func:`vpcalib.motion.animate.transition_from_state`, so position and
  velocity of every joint are continuous across the switch.

Segments are evaluated with the motion package's
:func:`~vpcalib.motion.animate.evaluate` / :func:`~vpcalib.motion.animate.evaluate_derivative`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpcalib.core._jax import jax
from vpcalib.core.hand import HandGeometry
from vpcalib.core.params import EnergyParams
from vpcalib.motion.animate import (
    DEFAULT_CHANGE_S,
    MotionParams,
    evaluate,
    evaluate_derivative,
    paper_motion,
    transition,
    transition_from_state,
)

_transition = jax.jit(transition, static_argnames=("bounded",))
_transition_from_state = jax.jit(transition_from_state, static_argnames=("bounded",))


@jax.jit
def _value_and_rate(coef, u):
    # one compiled call per frame instead of a dispatch per operation
    return evaluate(coef, u), evaluate_derivative(coef, u)


class UnknownChord(KeyError):
    """A chord name that the pose table does not hold (or holds without a pose)."""


@dataclass(frozen=True)
class Segment:
    """One change: Hermite coefficients over u = (t - t0_s) / duration_s in [0, 1].

    Attributes
    ----------
    chord : str
        Target chord id.
    t0_s, duration_s : float
        Start and length, s (clock of the caller).
    coef_a : (4, 5, 4) ndarray
        Power-basis coefficients of the normalised angles.
    coef_palm : (4, 6) ndarray
        Of the palm pose (wrist mm, rotation vector rad).
    retargeted : bool
        Whether it started mid-transition (from a moving hand).
    """

    chord: str
    t0_s: float
    duration_s: float
    coef_a: np.ndarray
    coef_palm: np.ndarray
    retargeted: bool = False

    @property
    def end_s(self) -> float:
        return self.t0_s + self.duration_s


@dataclass(frozen=True)
class LiveState:
    """The hand at one time: pose, velocity (per second) and the chord it is on or heading to."""

    t_s: float
    a: np.ndarray
    palm: np.ndarray
    a_dot: np.ndarray
    palm_dot: np.ndarray
    chord: str
    u: float
    changing: bool


def table_shapes(table: dict) -> dict:
    """{position id: (a (5, 4), palm (6,))} of every position with a pose."""
    out = {}
    for e in table.get("positions", []):
        if e.get("status") == "invalid" or "a" not in e:
            continue
        out[e["id"]] = (np.asarray(e["a"], dtype=float),
                        np.concatenate([e["palm"]["position_mm"], e["palm"]["rotvec_rad"]]).astype(float))
    return out


class LiveMotion:
    """Retargetable Hermite motion over a pose table (not thread-safe: callers lock).

    Parameters
    ----------
    table : dict
        A pose table (``vpcalib table``).
    start_chord : str or None
        The chord held at the start (default: the table's first position with a pose).
    motion : MotionParams or None
        Velocity weights (default the paper preset).
    min_change_s : float
        Shortest change, s; a chord requested sooner arrives after this (one frame, typically).
    """

    def __init__(self, table: dict, start_chord: str | None = None, motion: MotionParams | None = None,
                 min_change_s: float = 1.0 / 60.0):
        self.shapes = table_shapes(table)
        if not self.shapes:
            raise ValueError("the pose table has no position with a pose")
        self.hand = HandGeometry.from_json(table["hand"])
        self.params = EnergyParams.from_json(table["params"])
        self.motion = paper_motion() if motion is None else motion
        self.min_change_s = float(min_change_s)
        start = next(iter(self.shapes)) if start_chord is None else start_chord
        a, palm = self.shape(start)
        z = np.zeros((4,) + a.shape)
        z[3] = a
        zp = np.zeros((4, 6))
        zp[3] = palm
        self.segment = Segment(chord=start, t0_s=-np.inf, duration_s=1.0, coef_a=z, coef_palm=zp)

    def shape(self, chord: str):
        try:
            return self.shapes[chord]
        except KeyError:
            raise UnknownChord(chord) from None

    def warm_up(self) -> None:
        """Compile both change programs once, so the first live event does not pay for it."""
        keep = self.segment
        ids = list(self.shapes)
        other = ids[-1] if ids[-1] != keep.chord else ids[0]
        self.change_to(other, 0.0, 0.2)  # from rest
        self.state(0.1)
        self.change_to(keep.chord, 0.1, 0.3)  # retarget
        self.state(0.2)
        self.segment = keep

    def state(self, t_s: float) -> LiveState:
        """Pose and velocity at ``t_s``."""
        s = self.segment
        if t_s >= s.end_s:
            u = 1.0
        else:
            u = max(0.0, (t_s - s.t0_s) / s.duration_s)
        coef = np.concatenate([s.coef_a.reshape(4, -1), s.coef_palm], axis=1)
        x, dx = _value_and_rate(coef, float(u))
        x = np.array(x)  # a writable copy (scipy wants one)
        dx = np.array(dx) / s.duration_s if u < 1.0 else np.zeros_like(x)
        # rounding guard only (the bounded spline stays in [0, 1]), as in motion.animate
        a = np.clip(x[:20].reshape(5, 4), 0.0, 1.0)
        return LiveState(t_s=t_s, a=a, palm=x[20:], a_dot=dx[:20].reshape(5, 4), palm_dot=dx[20:],
                         chord=s.chord, u=u, changing=u < 1.0)

    def change_to(self, chord: str, now_s: float, arrive_s: float | None = None) -> Segment:
        """Start the change to ``chord`` at ``now_s``; arrive at ``arrive_s``.

        ``arrive_s`` None means now + the animator's default change time;
        an arrival sooner than ``min_change_s`` from now is moved to that.
        Raises :class:`UnknownChord`.
        """
        a1, p1 = self.shape(chord)
        if arrive_s is None:
            arrive_s = now_s + DEFAULT_CHANGE_S
        dur = max(float(arrive_s) - now_s, self.min_change_s)
        cur = self.state(now_s)
        if cur.changing:
            tr = _transition_from_state(cur.a, a1, cur.palm, p1, cur.a_dot * dur, cur.palm_dot * dur,
                                        self.params, self.motion)
        else:
            tr = _transition(cur.a, a1, cur.palm, p1, self.params, self.motion)
        self.segment = Segment(chord=chord, t0_s=float(now_s), duration_s=dur, coef_a=np.array(tr.coef_a),
                               coef_palm=np.array(tr.coef_palm), retargeted=cur.changing)
        return self.segment


__all__ = ["UnknownChord", "Segment", "LiveState", "LiveMotion", "table_shapes"]
