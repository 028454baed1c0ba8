"""Poses as VMC (Virtual Motion Capture protocol) OSC bundles.

One bundle per frame, time tag "immediately" (VMC receivers apply what they
get; a future time tag would make some wait), holding::

    /VMC/Ext/OK 1
    /VMC/Ext/T <time s, float>
    /VMC/Ext/Root/Pos "root" 0 0 0 0 0 0 1
    /VMC/Ext/Bone/Pos <bone> px py pz qx qy qz qw     (16 bones, vpcalib.motion.rig.BONES)
    /vpcalib/frame <seq int> <t s, double> <chord> <u float> <kind "tick"|"event">

Bone rotations are *local* (relative to the parent bone) and zero at the
rig's rest pose (:mod:`vpcalib.motion.rig`: every joint angle zero, fingers
straight), in Unity's left-handed frame (x right, y up, z forward, metres)
of an avatar in T-pose, as VMC receivers (VSeeFace, Unity's
EVMC4U, Blender's VMC add-ons) expect. The left hand in T-pose points along
−x with the palm down and the thumb forward, so the rig's palm frame maps
u → −x, v → +z, p → −y (:data:`PALM_TO_UNITY`, a reflection, because the
palm frame is right-handed and Unity's is left-handed); a rotation R of the
palm frame is S R Sᵀ in Unity's, quaternion (x, y, z, w) scalar last.
``LeftHand`` carries the palm's deviation from the nominal fretting
orientation (:data:`vpcalib.core.hand.R_NOMINAL`), so the receiver's arm
stays the avatar's; the wrist's position in the neck frame is not sent as a
bone (VMC bone positions are rest offsets).
"""
from __future__ import annotations

import numpy as np

from vpcalib.core.hand import R_NOMINAL, HandGeometry
from vpcalib.motion.rig import BONES, JOINT_BONES, ROOT_BONE, local_rotations, rest_translations

#: Default VMC receiver port (VSeeFace / EVMC4U default).
VMC_PORT = 39539
#: Palm frame (u, v, p) -> Unity (x, y, z): u -> -x, v -> +z, p -> -y (det -1).
PALM_TO_UNITY = np.array([[-1.0, 0.0, 0.0],
                          [0.0, 0.0, -1.0],
                          [0.0, 1.0, 0.0]])


def _quat_xyzw(m: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat().reshape(m.shape[:-2] + (4,))


def bone_quaternions(a, palm, hand: HandGeometry, rot: np.ndarray | None = None) -> np.ndarray:
    """Unity-frame local quaternions (x, y, z, w), shape (..., 16, 4), order :data:`~vpcalib.motion.rig.BONES`.

    Parameters
    ----------
    a : (..., 5, 4) normalised angles; palm : (..., 6) palm pose (wrist mm, rotation vector rad).
    rot : (..., 15, 3, 3) or None
        :func:`~vpcalib.motion.rig.local_rotations` of ``a`` if already computed.
    """
    from scipy.spatial.transform import Rotation

    a = np.asarray(a, dtype=float)
    palm = np.asarray(palm, dtype=float)
    rot = local_rotations(a, hand) if rot is None else rot
    dev = Rotation.from_rotvec(palm[..., 3:6].reshape(-1, 3)).as_matrix().reshape(palm.shape[:-1] + (3, 3))
    root = R_NOMINAL.T @ dev @ R_NOMINAL  # the deviation, in palm axes
    allr = np.concatenate([root[..., None, :, :], rot], axis=-3)
    s = PALM_TO_UNITY
    return _quat_xyzw(s @ allr @ s.T)


def bone_offsets_m(hand: HandGeometry) -> np.ndarray:
    """Rest translations (16, 3) in Unity axes, metres (LeftHand: 0)."""
    tr = rest_translations(hand)
    out = np.zeros((len(BONES), 3))
    for k, name in enumerate(JOINT_BONES):
        out[k + 1] = PALM_TO_UNITY @ tr[name] / 1000.0
    return out


def build_bundle(quats: np.ndarray, offsets_m: np.ndarray, *, seq: int, t_s: float, chord: str, u: float,
                 kind: str = "tick") -> bytes:
    """One VMC bundle (bytes) for quaternions (16, 4) and offsets (16, 3)."""
    from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
    from pythonosc.osc_message_builder import OscMessageBuilder

    def msg(addr, *args):
        m = OscMessageBuilder(address=addr)
        for v in args:
            if isinstance(v, tuple):
                m.add_arg(v[0], v[1])
            else:
                m.add_arg(v)
        return m.build()

    b = OscBundleBuilder(IMMEDIATELY)
    b.add_content(msg("/VMC/Ext/OK", 1))
    b.add_content(msg("/VMC/Ext/T", float(t_s)))
    b.add_content(msg("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
    q = np.asarray(quats, dtype=float)
    o = np.asarray(offsets_m, dtype=float)
    for k, name in enumerate(BONES):
        b.add_content(msg("/VMC/Ext/Bone/Pos", name, *map(float, o[k]), *map(float, q[k])))
    b.add_content(msg("/vpcalib/frame", int(seq), (float(t_s), "d"), str(chord), float(u), str(kind)))
    return b.build().dgram


def parse_bundle(dgram: bytes) -> dict:
    """Read one bundle back: {"seq", "t_s", "chord", "u", "kind", "quats": {bone: (4,)}, "offsets": {...}}.

    Raises ``pythonosc`` parse errors on a malformed datagram.
    """
    from pythonosc.osc_bundle import OscBundle
    from pythonosc.osc_message import OscMessage

    out = {"quats": {}, "offsets": {}}
    for m in OscBundle(dgram):
        if not isinstance(m, OscMessage):
            continue
        if m.address == "/VMC/Ext/Bone/Pos":
            name, *v = m.params
            out["offsets"][name] = np.array(v[:3])
            out["quats"][name] = np.array(v[3:7])
        elif m.address == "/vpcalib/frame":
            out["seq"], out["t_s"], out["chord"], out["u"], out["kind"] = m.params
    return out


__all__ = ["VMC_PORT", "PALM_TO_UNITY", "bone_quaternions", "bone_offsets_m", "build_bundle", "parse_bundle",
           "ROOT_BONE"]
