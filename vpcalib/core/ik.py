"""Closed-form inverse kinematics for a starting point of the minimiser.

With the palm at its prior mean, each pressing finger is aimed at its
target: the abduction turns the finger's plane through the target, and the
planar three-joint chain is solved with the DIP tied to the PIP
(theta_DIP = :data:`DIP_PIP_RATIO` theta_PIP, the usual tendon coupling of a
free finger, e.g. Rijpkema & Girard, SIGGRAPH 1991), which leaves one unknown
found by bisection. Angles are clipped into their ranges; non-pressing fingers
and the thumb start relaxed (a⁰). The minimiser then needs a few steps instead
of tens from the relaxed hand, whose fingertips start ~100 mm off target.
"""
from __future__ import annotations

from vpcalib.core._jax import jax, jnp
from vpcalib.core.chords import ChordTargets
from vpcalib.core.energy import pack, palm_prior_mean
from vpcalib.core.hand import FINGER_SPLAY_DEG, HandGeometry, palm_rotation
from vpcalib.core.params import EnergyParams

DIP_PIP_RATIO = 2.0 / 3.0
_BISECT_STEPS = 30


def _chain(l1, l2, l3, phi2):
    """Tip of the planar chain in the proximal segment's frame (MCP at 0)."""
    c3 = (1.0 + DIP_PIP_RATIO) * phi2
    return l1 + l2 * jnp.cos(phi2) + l3 * jnp.cos(c3), l2 * jnp.sin(phi2) + l3 * jnp.sin(c3)


def finger_ik(a0: jax.Array, palm: jax.Array, targets: ChordTargets, hand: HandGeometry) -> jax.Array:
    """Normalised angles (5, 4) aiming each pressing finger at its target.

    Parameters
    ----------
    a0 : (5, 4) array
        Angles for fingers that press nothing (and the thumb).
    palm : (6,) array
        Palm pose the fingers are solved for.
    targets : ChordTargets
        One chord.
    hand : HandGeometry
    """
    rot = palm_rotation(palm)
    q = (targets.tip_mm - palm[:3]) @ rot          # targets in the palm frame (5, 3)
    d = q - hand.bases_mm
    lo, hi = hand.rom_rad[..., 0], hand.rom_rad[..., 1]
    ang = jnp.arctan2(d[:, 1], d[:, 0])
    splay = jnp.concatenate([jnp.zeros(1), jnp.radians(jnp.asarray(FINGER_SPLAY_DEG))])
    abd = jnp.clip(ang - splay, lo[:, 0], hi[:, 0])
    turn = splay + abd
    rho = d[:, 0] * jnp.cos(turn) + d[:, 1] * jnp.sin(turn)
    h = d[:, 2]
    dist = jnp.sqrt(rho ** 2 + h ** 2)
    l1, l2, l3 = hand.segments_mm[:, 0], hand.segments_mm[:, 1], hand.segments_mm[:, 2]

    def reach(phi2):
        x, y = _chain(l1, l2, l3, phi2)
        return jnp.sqrt(x * x + y * y)

    # Reach falls monotonically as the chain folds (phi2 from 0 to the PIP
    # limit); bisect for reach == dist.
    a_lo = jnp.zeros(5)
    a_hi = hi[:, 2]

    def step(_, bounds):
        b_lo, b_hi = bounds
        mid = 0.5 * (b_lo + b_hi)
        too_long = reach(mid) > dist
        return jnp.where(too_long, mid, b_lo), jnp.where(too_long, b_hi, mid)

    b_lo, b_hi = jax.lax.fori_loop(0, _BISECT_STEPS, step, (a_lo, a_hi))
    phi2 = 0.5 * (b_lo + b_hi)
    x, y = _chain(l1, l2, l3, phi2)
    phi1 = jnp.arctan2(h, rho) - jnp.arctan2(y, x)
    theta = jnp.stack([abd, phi1, phi2, DIP_PIP_RATIO * phi2], axis=1)
    a_ik = jnp.clip((theta - lo) / (hi - lo), 0.0, 1.0)
    use = (targets.press > 0) & (jnp.arange(5) > 0)
    return jnp.where(use[:, None], a_ik, a0)


def initial_guess(params: EnergyParams, targets: ChordTargets, hand: HandGeometry) -> jax.Array:
    """Flat (26,) start: palm at its prior mean, pressing fingers by IK."""

    palm = palm_prior_mean(params, targets)
    a = finger_ik(jnp.clip(params.a0, 0.0, 1.0), palm, targets, hand)
    return pack(a, palm)
