"""The hand: degrees of freedom, ranges of motion, segment lengths, kinematics.

Layout of the normalised joint values ``a`` (shape ``(5, 4)``, float64, each in
[0, 1]); row ``i`` is the finger (0 thumb, 1 index, 2 middle, 3 ring,
4 little), column ``j`` the degree of freedom:

============  ==================  ==========  ==========  ==========
finger        j = 0               j = 1       j = 2       j = 3
============  ==================  ==========  ==========  ==========
thumb         CMC palmar abduct.  CMC flex.   MCP flex.   IP flex.
index..little MCP ab/adduction    MCP flex.   PIP flex.   DIP flex.
============  ==================  ==========  ==========  ==========

Columns 1..3 are the paper's flexion joints j = 1, 2, 3 (its a_ij); column 0 is
the abduction DOF vpcalib adds. Angle = lo + a (hi - lo) with ``(lo, hi)`` from
:data:`ROM_DEG`.

Ranges of motion follow the American Academy of Orthopaedic Surgeons table
(Greene & Heckman, *The Clinical Measurement of Joint Motion*, AAOS 1994:
finger MCP flexion 90°, hyperextension to 20-45°, PIP 100°, DIP 90°, MCP
abduction about 20°; thumb palmar abduction 70°, MCP flexion 50-60°, IP 80°)
and the functional values of Hume et al., "Functional range of motion of the
joints of the hand", J. Hand Surg. 15A:240-243 (1990).

Segment lengths are fractions of hand length (wrist crease to middle
fingertip) from Buryanov & Kotiuk, "Proportions of Hand Segments",
Int. J. Morphol. 28(3):755-758 (2010), table 1 (metacarpal and phalanx
lengths of each ray as a ratio of hand length). Knuckle spacing across the
palm is a modelling choice (hand breadth about 0.45 hand length, Pheasant,
*Bodyspace*, 2nd ed., 1996), documented in :data:`MCP_LATERAL`.

Frames and units: the palm frame has its origin at the wrist landmark, axes
u (distal, towards the middle MCP), v (radial, towards the thumb) and
p = u x v (palmar normal, the side the fingers flex to). Lengths are mm,
angles radians unless a name says ``_deg``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from vpcalib.core._jax import host_array, jax, jnp

N_FINGERS = 5
N_DOF = 4
FINGER_NAMES = ("thumb", "index", "middle", "ring", "little")
DOF_NAMES = (
    ("cmc_abd", "cmc_flex", "mcp_flex", "ip_flex"),
    ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex"),
    ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex"),
    ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex"),
    ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex"),
)
#: MediaPipe Hands / OpenPose landmark names, in their order (DESIGN §5).
LANDMARK_NAMES = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)
N_LANDMARKS = 21
#: Landmark index of each fingertip p_i (thumb..little).
TIP_LANDMARKS = (4, 8, 12, 16, 20)

#: Range of motion (lo, hi) in degrees per finger and DOF (see module doc).
ROM_DEG = np.array([
    [[0.0, 70.0], [0.0, 50.0], [0.0, 60.0], [-10.0, 80.0]],     # thumb
    [[-20.0, 20.0], [-20.0, 90.0], [0.0, 100.0], [-10.0, 90.0]],  # index
    [[-20.0, 20.0], [-20.0, 90.0], [0.0, 100.0], [-10.0, 90.0]],  # middle
    [[-20.0, 20.0], [-20.0, 90.0], [0.0, 100.0], [-10.0, 90.0]],  # ring
    [[-20.0, 20.0], [-20.0, 90.0], [0.0, 100.0], [-10.0, 90.0]],  # little
])

#: Buryanov & Kotiuk (2010) ratios to hand length: ray -> (metacarpal,
#: proximal, middle, distal); the thumb has no middle phalanx.
SEGMENT_RATIOS = np.array([
    [0.251, 0.196, 0.000, 0.158],
    [0.374, 0.265, 0.143, 0.097],
    [0.373, 0.277, 0.170, 0.108],
    [0.336, 0.259, 0.165, 0.107],
    [0.295, 0.206, 0.117, 0.093],
])
#: Carpus depth, wrist crease to metacarpal bases, as a hand-length ratio:
#: what remains of the middle ray (1 - 0.373 - 0.277 - 0.170 - 0.108).
CARPAL_RATIO = 0.072
#: Lateral (v) position of the index..little MCPs, as hand-length ratios.
MCP_LATERAL = np.array([0.105, 0.0, -0.095, -0.180])
#: Thumb CMC in the palm frame (u, v, p) as hand-length ratios.
THUMB_CMC = np.array([0.10, 0.11, 0.03])
#: Direction of the thumb metacarpal at zero abduction and flexion, degrees
#: from u towards v, in the palm plane.
THUMB_BASE_DEG = 55.0
#: Resting splay of index..little in the palm plane, degrees towards v.
FINGER_SPLAY_DEG = np.array([6.0, 0.0, -6.0, -12.0])

DEFAULT_HAND_LENGTH_MM = 185.0  # adult mean, between male (~190) and female (~175)


def _pytree(cls):
    names = [f.name for f in cls.__dataclass_fields__.values() if f.metadata.get("static") is not True]
    statics = [f.name for f in cls.__dataclass_fields__.values() if f.metadata.get("static") is True]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=statics)


@_pytree
@dataclass(frozen=True)
class HandGeometry:
    """Segment lengths and palm layout of one hand (a pytree of arrays).

    Attributes
    ----------
    segments_mm : (5, 3) array
        Moving segment lengths per finger, proximal to distal: thumb
        metacarpal, proximal, distal; fingers proximal, middle, distal.
    bases_mm : (5, 3) array
        Chain base per finger in the palm frame (u, v, p), mm: thumb CMC,
        finger MCPs. These are landmarks 1, 5, 9, 13, 17.
    rom_rad : (5, 4, 2) array
        (lo, hi) range of motion per DOF, radians.
    """

    segments_mm: jax.Array
    bases_mm: jax.Array
    rom_rad: jax.Array

    def with_scale(self, factor) -> "HandGeometry":
        """Every length multiplied by ``factor`` (a bigger or smaller hand)."""
        return replace(self, segments_mm=self.segments_mm * factor, bases_mm=self.bases_mm * factor)

    def to_json(self) -> dict:
        return {"segments_mm": np.asarray(self.segments_mm).tolist(),
                "bases_mm": np.asarray(self.bases_mm).tolist(),
                "rom_deg": np.degrees(np.asarray(self.rom_rad)).tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "HandGeometry":
        return cls(segments_mm=host_array(d["segments_mm"], dtype=float),
                   bases_mm=host_array(d["bases_mm"], dtype=float),
                   rom_rad=host_array(np.radians(np.asarray(d["rom_deg"], dtype=float))))


def hand_from_length(hand_length_mm: float = DEFAULT_HAND_LENGTH_MM) -> HandGeometry:
    """A hand of the given length with Buryanov & Kotiuk (2010) proportions.

    Parameters
    ----------
    hand_length_mm : float
        Wrist crease to the tip of the middle finger, mm (must be > 0).
    """
    if not (hand_length_mm > 0 and np.isfinite(hand_length_mm)):
        raise ValueError(f"hand_length_mm must be a positive number, got {hand_length_mm!r}")
    hl = float(hand_length_mm)
    r = SEGMENT_RATIOS
    segments = np.stack([r[0, [0, 1, 3]]] + [r[i, 1:] for i in range(1, 5)]) * hl
    bases = np.zeros((5, 3))
    bases[0] = THUMB_CMC * hl
    for k, i in enumerate(range(1, 5)):
        v = MCP_LATERAL[k]
        bases[i] = [CARPAL_RATIO + np.sqrt(r[i, 0] ** 2 - v ** 2), v, 0.0]
        bases[i] *= hl
    return HandGeometry(segments_mm=host_array(segments), bases_mm=host_array(bases),
                        rom_rad=host_array(np.radians(ROM_DEG)))


def hand_length_of(hand: HandGeometry) -> float:
    """The hand length (wrist crease to middle tip, mm) a hand's middle-finger phalanges imply
    (their Buryanov & Kotiuk ratios): the length :func:`hand_from_length` was given, for a fitted
    hand the length of the same middle finger."""
    seg = np.asarray(hand.segments_mm, dtype=float)
    return float(seg[2].sum() / SEGMENT_RATIOS[2, 1:].sum())


def angles_rad(a: jax.Array, hand: HandGeometry) -> jax.Array:
    """Joint angles (radians) from normalised values: lo + a (hi - lo).

    ``a`` has shape (..., 5, 4); the result has the same shape.
    """
    lo, hi = hand.rom_rad[..., 0], hand.rom_rad[..., 1]
    return lo + a * (hi - lo)


def normalise_angles(theta_rad: jax.Array, hand: HandGeometry) -> jax.Array:
    """Inverse of :func:`angles_rad`."""
    lo, hi = hand.rom_rad[..., 0], hand.rom_rad[..., 1]
    return (theta_rad - lo) / (hi - lo)


#: -ε_ijk (Levi-Civita): K_ij = _CROSS_ijk r_k is the cross-product matrix of r.
_CROSS = np.zeros((3, 3, 3))
_CROSS[0, 1, 2], _CROSS[0, 2, 1] = -1.0, 1.0
_CROSS[1, 0, 2], _CROSS[1, 2, 0] = 1.0, -1.0
_CROSS[2, 0, 1], _CROSS[2, 1, 0] = -1.0, 1.0


def rotation_matrix(rotvec: jax.Array) -> jax.Array:
    """Rotation matrix (3, 3) of a rotation vector (axis x angle, radians).

    Rodrigues' formula with a series near zero so that value and gradient are
    finite at the identity.
    """
    th2 = jnp.dot(rotvec, rotvec)
    small = th2 < 1e-12
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    s = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    c = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    # the cross-product matrix [[0, -z, y], [z, 0, -x], [-y, x, 0]] as one
    # contraction (element by element it was a fifth of the kinematics' program)
    k = jnp.einsum("ijk,k->ij", _CROSS, rotvec)
    return jnp.eye(3) + s * k + c * (k @ k)


#: Nominal palm orientation on the neck (columns u, v, p in the neck frame):
#: the fingers reach up over the treble edge and across the strings, slanted
#: towards the nut (u); the thumb side (v) points to the nut and behind the
#: neck; the palm (p) faces the fretboard's treble edge. These directions are
#: the mean palm orientation of the built-in chord library's minima (paper
#: preset), rounded, so the palm prior's rotation is centred at zero.
_U = np.array([-0.36, -0.37, 0.86])
_U = _U / np.linalg.norm(_U)
_V = np.array([-0.87, -0.20, -0.45])
_V = _V - _V.dot(_U) * _U
_V = _V / np.linalg.norm(_V)
R_NOMINAL = np.stack([_U, _V, np.cross(_U, _V)], axis=1)


def palm_rotation(palm: jax.Array) -> jax.Array:
    """Palm-to-neck rotation (3, 3) for a palm pose (6,) = (t_mm(3), r_rad(3))."""
    return rotation_matrix(palm[3:6]) @ jnp.asarray(R_NOMINAL)


def landmarks_palm(a: jax.Array, hand: HandGeometry) -> jax.Array:
    """The 21 landmarks (21, 3) in the palm frame (u, v, p), mm.

    Parameters
    ----------
    a : (5, 4) array
        Normalised joint values, see module doc.
    hand : HandGeometry
    """
    th = angles_rad(a, hand)
    seg = hand.segments_mm
    u = jnp.array([1.0, 0.0, 0.0])
    v = jnp.array([0.0, 1.0, 0.0])
    p = jnp.array([0.0, 0.0, 1.0])
    pts = [jnp.zeros(3)]

    # Thumb: metacarpal direction from CMC abduction (towards p) and CMC
    # flexion (across the palm, towards u); MCP and IP bend it further
    # towards the palmar side.
    psi = jnp.radians(THUMB_BASE_DEG) - th[0, 1]
    base_dir = jnp.cos(psi) * u + jnp.sin(psi) * v
    d_meta = jnp.cos(th[0, 0]) * base_dir + jnp.sin(th[0, 0]) * p
    bend = p - jnp.dot(p, d_meta) * d_meta
    bend = bend / jnp.linalg.norm(bend)
    phi1 = th[0, 2]
    phi2 = th[0, 2] + th[0, 3]
    cmc = hand.bases_mm[0]
    mcp = cmc + seg[0, 0] * d_meta
    ip = mcp + seg[0, 1] * (jnp.cos(phi1) * d_meta + jnp.sin(phi1) * bend)
    tip = ip + seg[0, 2] * (jnp.cos(phi2) * d_meta + jnp.sin(phi2) * bend)
    pts += [cmc, mcp, ip, tip]

    # Fingers: abduction turns the finger in the palm plane about p, then the
    # three flexions bend it in the plane spanned by its direction and p. The
    # four fingers share this chain, so it is written once on (4,) arrays:
    # unrolled per finger it was most of the solver's compiled program
    # (docs/speed.md).
    ang = jnp.radians(jnp.asarray(FINGER_SPLAY_DEG)) + th[1:, 0]             # (4,)
    c1 = th[1:, 1]
    c2 = c1 + th[1:, 2]
    c3 = c2 + th[1:, 3]
    c = jnp.stack([c1, c2, c3], axis=1)                                       # (4, 3)
    cos_c = jnp.cos(c)
    # cos(c) f + sin(c) p with f = cos(ang) u + sin(ang) v
    dirs = jnp.stack([cos_c * jnp.cos(ang)[:, None], cos_c * jnp.sin(ang)[:, None], jnp.sin(c)],
                     axis=-1)                                                 # (4, 3 segments, 3)
    m = hand.bases_mm[1:]                                                     # (4, 3)
    pip = m + seg[1:, 0, None] * dirs[:, 0]
    dip = pip + seg[1:, 1, None] * dirs[:, 1]
    t = dip + seg[1:, 2, None] * dirs[:, 2]
    fingers = jnp.stack([m, pip, dip, t], axis=1).reshape(16, 3)
    return jnp.concatenate([jnp.stack(pts), fingers])


def forward_kinematics(a: jax.Array, palm: jax.Array, hand: HandGeometry) -> jax.Array:
    """The 21 landmarks (21, 3) in the neck frame, mm, MediaPipe order.

    Parameters
    ----------
    a : (5, 4) array
        Normalised joint values in [0, 1].
    palm : (6,) array
        Palm pose: wrist position in the neck frame (mm, x y z) then a
        rotation vector (rad) applied on top of :data:`R_NOMINAL`.
    hand : HandGeometry

    Notes
    -----
    Batch with ``jax.vmap``. The neck frame is DESIGN §4: x along the neck
    from the nut, y across from the 6th string to the 1st, z out of the board.
    """
    return palm[:3] + landmarks_palm(a, hand) @ palm_rotation(palm).T


# Derivatives of the chain in closed form (issue 20: the Newton and
# Gauss-Newton steps' derivatives, where nested forward and reverse passes
# through :func:`landmarks_palm` were most of a step). Every finger is one
# planar-after-a-turn chain: its three moving segments point along
#   d(ang, c) = (cos c cos ang, cos c sin ang, sin c)
# in the palm frame, with one turn ``ang`` and cumulative bends c_s = e_1 + ... + e_s.
# Fingers: ang = splay + th_0, e = (th_1, th_2, th_3). The thumb's bend
# direction (p - (p.d) d normalised) is sign(cos th_0) d_c, so it is the same
# chain with ang = THUMB_BASE - th_1 and e = (th_0, s th_2, s th_3), s = sign(cos th_0).
# Sums over the three segments are written as slices and adds: XLA's CPU
# backend fuses those into one loop, where masked sums over a length-3 axis
# ran 2.7x slower (ad hoc timing).


class FingerChain(NamedTuple):
    """The energy's landmarks of :func:`landmarks_palm` and their derivatives.

    Attributes
    ----------
    q_mm : (5, 3, 3)
        [finger, landmark, xyz]: PIP, DIP, tip (thumb: MCP, IP, tip) in the
        palm frame, mm: ``_finger_rows(landmarks_palm(a, hand))[:, 1:]``.
    dq_mm : (5, 3, 3, 4)
        d q_mm / d a[finger, k], mm per normalised unit (a landmark depends
        on its own finger's four values only).
    seg_mm, seg_turn2, seg_turn_bend : (5, 3, 3)
        Per segment s (proximal to distal): L_s d, L_s d2d/dang2 and
        L_s d2d/dang dc (d2d/dc2 is -d), for :func:`finger_chain_curvature`.
    coef : (5, 4)
        d(ang, e_1, e_2, e_3) / d a of the DOF each drives (thumb: DOFs 1, 0, 2, 3).
    """

    q_mm: jax.Array
    dq_mm: jax.Array
    seg_mm: jax.Array
    seg_turn2: jax.Array
    seg_turn_bend: jax.Array
    coef: jax.Array


def _cumulative(v):
    """(5, 3 segments, ...) -> (5, 3 landmarks, ...): landmark j sums segments 0..j."""
    return jnp.stack([v[:, 0], v[:, 0] + v[:, 1], v[:, 0] + v[:, 1] + v[:, 2]], axis=1)


def _from_distal(v):
    """(5, 3, ...) -> (5, 3, ...): entry k sums entries k..2 (the landmarks segment k moves,
    or the segments bend k turns)."""
    return jnp.stack([v[:, 0] + v[:, 1] + v[:, 2], v[:, 1] + v[:, 2], v[:, 2]], axis=1)


def _from_chain_order(x):
    """Last axis in chain order (ang, e_1, e_2, e_3) -> DOF order: the thumb's turn is DOF 1."""
    thumb = jnp.stack([x[:1, ..., 1], x[:1, ..., 0], x[:1, ..., 2], x[:1, ..., 3]], axis=-1)
    return jnp.concatenate([thumb, x[1:]])


def finger_chain(a: jax.Array, hand: HandGeometry) -> FingerChain:
    """The PIP, DIP and tip landmarks (thumb: MCP, IP, tip) of every finger in
    the palm frame and their exact first derivatives, in closed form.

    Parameters
    ----------
    a : (5, 4) array
        Normalised joint values (any values: the thumb's sign is kept).
    hand : HandGeometry

    Returns
    -------
    FingerChain
        Equal to :func:`landmarks_palm`'s rows and ``jax.jacfwd`` of them to
        rounding (``tests/test_solve_hessian.py``).
    """
    th = angles_rad(a, hand)
    scale = hand.rom_rad[..., 1] - hand.rom_rad[..., 0]                      # (5, 4) rad per unit
    s = jnp.where(jnp.cos(th[0, 0]) < 0, -1.0, 1.0)
    ang = jnp.concatenate([jnp.radians(THUMB_BASE_DEG) - th[:1, 1],
                           jnp.radians(jnp.asarray(FINGER_SPLAY_DEG)) + th[1:, 0]])   # (5,)
    e = jnp.concatenate([jnp.stack([th[0, 0], s * th[0, 2], s * th[0, 3]])[None], th[1:, 1:]])  # (5, 3)
    c = _cumulative(e)                                                        # (5, 3) bends
    coef = jnp.concatenate([jnp.stack([-scale[0, 1], scale[0, 0], s * scale[0, 2], s * scale[0, 3]])[None],
                            scale[1:]])                                       # (5, 4) per chain angle
    ca, sa = jnp.cos(ang)[:, None], jnp.sin(ang)[:, None]
    cc, sc = jnp.cos(c), jnp.sin(c)
    length = hand.segments_mm[..., None]
    zero = jnp.zeros_like(cc)
    seg = length * jnp.stack([cc * ca, cc * sa, sc], axis=-1)                 # (5, 3, 3) [f, s, xyz]
    turn = length * jnp.stack([-cc * sa, cc * ca, zero], axis=-1)
    bend = length * jnp.stack([-sc * ca, -sc * sa, cc], axis=-1)
    turn2 = length * jnp.stack([-cc * ca, -cc * sa, zero], axis=-1)
    turn_bend = length * jnp.stack([sc * sa, -sc * ca, zero], axis=-1)
    b0, b1, b2 = bend[:, 0], bend[:, 1], bend[:, 2]
    z = jnp.zeros_like(b0)
    # d landmark j / d e_k: the bends of segments k..j
    d_phi = jnp.stack([_cumulative(turn), _cumulative(bend), jnp.stack([z, b1, b1 + b2], axis=1),
                       jnp.stack([z, z, b2], axis=1)], axis=-1) * coef[:, None, None, :]   # [f, j, c, phi]
    q = hand.bases_mm[:, None, :] + _cumulative(seg)
    return FingerChain(q, _from_chain_order(d_phi), seg, turn2, turn_bend, coef)


def finger_chain_curvature(chain: FingerChain, nu: jax.Array) -> jax.Array:
    """Sum over landmarks of nu . d2q / da_k da_m per finger, (5, 4, 4).

    ``nu`` (5, 3, 3) weighs each landmark of ``chain.q_mm`` (the energy's
    gradient in the palm frame): the second-order part of the Hessian of
    sum nu . q(a).
    """
    # nu beyond segment s (the landmarks it moves), then dotted with each segment's terms
    w = _from_distal(nu)                                                     # [f, s, c]
    dot = lambda u: jnp.sum(w * u, axis=-1)  # noqa: E731                  (5, 3 segments)
    t2, tb, bb = dot(chain.seg_turn2), dot(chain.seg_turn_bend), -dot(chain.seg_mm)
    tb, bb = _from_distal(tb), _from_distal(bb)                             # bend k: segments s >= k
    t_0, t_1, t_2 = tb[:, 0], tb[:, 1], tb[:, 2]
    b_0, b_1, b_2 = bb[:, 0], bb[:, 1], bb[:, 2]
    rows = [[t2[:, 0] + t2[:, 1] + t2[:, 2], t_0, t_1, t_2],
            [t_0, b_0, b_1, b_2],
            [t_1, b_1, b_1, b_2],
            [t_2, b_2, b_2, b_2]]
    t_phi = jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=1)          # (5, 4, 4) in chain order
    t_phi = t_phi * chain.coef[:, :, None] * chain.coef[:, None, :]
    t_phi = _from_chain_order(t_phi)
    return _from_chain_order(jnp.swapaxes(t_phi, 1, 2))                       # symmetric: rows as columns
