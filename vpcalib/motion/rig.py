"""The hand as a rig: named bones, rest pose and one local rotation per joint.

The kinematic chain of :func:`vpcalib.core.hand.landmarks_palm` written as a
tree of bones, so that a pose can drive a humanoid hand (VMC, glTF, BVH).
Bone names are Unity's humanoid hand bones (``HumanBodyBones``) of the
*left* hand, the fretting hand:

* ``LeftHand``: the wrist landmark, frame = the palm frame (u distal,
  v radial towards the thumb, p = u x v palmar), placed in the neck frame by
  the palm pose (:func:`vpcalib.core.hand.palm_rotation`).
* ``Left<Finger>Proximal``, ``...Intermediate``, ``...Distal`` for
  Thumb, Index, Middle, Ring, Little. For the thumb Unity's Proximal is the
  metacarpal (at the CMC), Intermediate the proximal phalanx (MCP), Distal
  the distal phalanx (IP); for a finger Proximal sits at the MCP.

Every bone's local frame has its x axis along the bone. The bone's local
rotation relative to its parent is, with R_p(θ) a rotation about the palm
normal p and R_-v(θ) about -v (the flexion axis, so that positive flexion
turns u towards p):

===================  =========================================  ===================
bone                 local rotation                             translation (parent)
===================  =========================================  ===================
finger Proximal      R_p(splay) · R_p(abd) · R_-v(MCP flex)      MCP base (palm frame)
finger Intermediate  R_-v(PIP flex)                             (proximal length, 0, 0)
finger Distal        R_-v(DIP flex)                             (middle length, 0, 0)
thumb Proximal       R_p(55°) · R_p(−CMC flex) · R_-v(CMC abd)  CMC base (palm frame)
thumb Intermediate   R_-v(MCP flex)                             (metacarpal, 0, 0)
thumb Distal         R_-v(IP flex)                              (proximal, 0, 0)
===================  =========================================  ===================

(splay = :data:`~vpcalib.core.hand.FINGER_SPLAY_DEG`, 55° =
:data:`~vpcalib.core.hand.THUMB_BASE_DEG`). The **rest pose** is every joint
angle zero: fingers straight in the palm plane along their splay, thumb
metacarpal in the palm plane 55° from u towards v. Composing the rotations
and translations down the tree gives exactly the landmarks of
:func:`~vpcalib.core.hand.landmarks_palm` (tested). ``*Tip`` end points
(translation = distal length) close each chain.
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.hand import FINGER_SPLAY_DEG, R_NOMINAL, THUMB_BASE_DEG, HandGeometry, angles_rad

FINGERS = ("Thumb", "Index", "Middle", "Ring", "Little")
PHALANGES = ("Proximal", "Intermediate", "Distal")
#: The 15 joint bones, finger-major (thumb first), proximal to distal.
JOINT_BONES = tuple(f"Left{f}{p}" for f in FINGERS for p in PHALANGES)
ROOT_BONE = "LeftHand"
#: All 16 bones, root first.
BONES = (ROOT_BONE,) + JOINT_BONES
#: Parent of each bone (None for the root).
PARENT = {ROOT_BONE: None, **{f"Left{f}Proximal": ROOT_BONE for f in FINGERS},
          **{f"Left{f}Intermediate": f"Left{f}Proximal" for f in FINGERS},
          **{f"Left{f}Distal": f"Left{f}Intermediate" for f in FINGERS}}
#: Landmark index (MediaPipe order) at the origin of each joint bone, and of each chain's tip.
BONE_LANDMARK = {f"Left{f}{p}": 1 + 4 * i + j for i, f in enumerate(FINGERS) for j, p in enumerate(PHALANGES)}
TIP_LANDMARK = {f: 4 + 4 * i for i, f in enumerate(FINGERS)}


def _rot_p(th):
    """Rotations about the palm normal p = z, (..., 3, 3)."""
    c, s = np.cos(th), np.sin(th)
    z, o = np.zeros_like(th), np.ones_like(th)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rot_mv(th):
    """Rotations about -v = -y (u turns towards p), (..., 3, 3)."""
    c, s = np.cos(th), np.sin(th)
    z, o = np.zeros_like(th), np.ones_like(th)
    return np.stack([np.stack([c, z, -s], -1), np.stack([z, o, z], -1), np.stack([s, z, c], -1)], -2)


def local_rotations(a, hand: HandGeometry) -> np.ndarray:
    """Local rotation matrix of every joint bone, (..., 15, 3, 3), order :data:`JOINT_BONES`.

    Parameters
    ----------
    a : (..., 5, 4) array
        Normalised joint values (see :mod:`vpcalib.core.hand`).
    hand : HandGeometry
        For the ranges of motion (a -> radians).
    """
    # numpy ranges: the JAX arrays of HandGeometry would dispatch per operation (ms per frame, live)
    lo_hi = HandGeometry(segments_mm=hand.segments_mm, bases_mm=hand.bases_mm, rom_rad=np.asarray(hand.rom_rad))
    th = np.asarray(angles_rad(np.asarray(a, dtype=float), lo_hi))
    # every bone is R_p(P) · R_-v(V), batched over the 15 bones (one pass, no per-bone arrays)
    p_ang = np.zeros(th.shape[:-2] + (15,))
    v_ang = np.empty(th.shape[:-2] + (15,))
    p_ang[..., 0] = np.radians(THUMB_BASE_DEG) - th[..., 0, 1]
    v_ang[..., 0] = th[..., 0, 0]
    v_ang[..., 1] = th[..., 0, 2]
    v_ang[..., 2] = th[..., 0, 3]
    for i in range(1, 5):
        p_ang[..., 3 * i] = np.radians(FINGER_SPLAY_DEG[i - 1]) + th[..., i, 0]
        v_ang[..., 3 * i:3 * i + 3] = th[..., i, 1:4]
    return _rot_p(p_ang) @ _rot_mv(v_ang)


def rest_translations(hand: HandGeometry) -> dict:
    """Translation (mm, parent frame) of every joint bone and of each ``Left<Finger>Tip`` end."""
    seg = np.asarray(hand.segments_mm, dtype=float)
    bases = np.asarray(hand.bases_mm, dtype=float)
    out = {}
    for i, f in enumerate(FINGERS):
        out[f"Left{f}Proximal"] = bases[i].copy()
        out[f"Left{f}Intermediate"] = np.array([seg[i, 0], 0.0, 0.0])
        out[f"Left{f}Distal"] = np.array([seg[i, 1], 0.0, 0.0])
        out[f"Left{f}Tip"] = np.array([seg[i, 2], 0.0, 0.0])
    return out


def palm_matrices(palm) -> np.ndarray:
    """Palm-to-neck rotation (..., 3, 3) of palm poses (..., 6), as :func:`~vpcalib.core.hand.palm_rotation`."""
    from scipy.spatial.transform import Rotation

    palm = np.asarray(palm, dtype=float)
    r = Rotation.from_rotvec(palm[..., 3:6].reshape(-1, 3)).as_matrix()
    return (r @ R_NOMINAL).reshape(palm.shape[:-1] + (3, 3))


def chain_landmarks(rot: np.ndarray, hand: HandGeometry) -> np.ndarray:
    """Landmarks (..., 21, 3) in the palm frame, mm, by composing the rig (a check of the rig)."""
    tr = rest_translations(hand)
    rot = np.asarray(rot)
    pts = np.zeros(rot.shape[:-3] + (21, 3))
    for i, f in enumerate(FINGERS):
        frame = np.broadcast_to(np.eye(3), rot.shape[:-3] + (3, 3))
        pos = np.zeros(rot.shape[:-3] + (3,))
        for j, p in enumerate(PHALANGES + ("Tip",)):
            name = f"Left{f}{p}"
            pos = pos + np.einsum("...ij,j->...i", frame, tr[name])
            pts[..., 1 + 4 * i + j, :] = pos
            if j < 3:
                frame = frame @ rot[..., 3 * i + j, :, :]
    return pts


__all__ = ["FINGERS", "PHALANGES", "JOINT_BONES", "ROOT_BONE", "BONES", "PARENT", "BONE_LANDMARK",
           "TIP_LANDMARK", "local_rotations", "rest_translations", "palm_matrices", "chain_landmarks"]
