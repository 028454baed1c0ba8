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

import struct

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


def _message(addr, *args) -> bytes:
    from pythonosc.osc_message_builder import OscMessageBuilder

    m = OscMessageBuilder(address=addr)
    for v in args:
        if isinstance(v, tuple):
            m.add_arg(v[0], v[1])
        else:
            m.add_arg(v)
    return m.build().dgram


class VmcEncoder:
    """Builds VMC bundles fast: python-osc encodes every message once as a template; per frame only
    the float32 fields that change (time, quaternions) are overwritten in place, and the frame's
    ``/vpcalib/frame`` message is encoded afresh. Bundle framing is OSC 1.0's: ``#bundle``, the
    time tag "immediately", then (size, message) pairs.

    Parameters
    ----------
    offsets_m : (16, 3) bone offsets (:func:`bone_offsets_m`).
    """

    def __init__(self, offsets_m: np.ndarray):
        from pythonosc.parsing.ntp import IMMEDIATELY

        self._head = b"#bundle\x00" + IMMEDIATELY
        o = np.asarray(offsets_m, dtype=float)
        self._ok = _message("/VMC/Ext/OK", 1)
        self._t = bytearray(_message("/VMC/Ext/T", 0.0))
        self._root = _message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
        self._bones = [bytearray(_message("/VMC/Ext/Bone/Pos", name, *map(float, o[k]), 0.0, 0.0, 0.0, 1.0))
                       for k, name in enumerate(BONES)]

    def encode(self, quats: np.ndarray, *, seq: int, t_s: float, chord: str, u: float, kind: str = "tick") -> bytes:
        """One bundle (bytes) for quaternions (16, 4) (x, y, z, w)."""
        struct.pack_into(">f", self._t, len(self._t) - 4, float(t_s))
        q = np.asarray(quats, dtype=">f4")
        msgs = [self._ok, bytes(self._t), self._root]
        for k, m in enumerate(self._bones):
            m[-16:] = q[k].tobytes()  # the last four float32 arguments: qx qy qz qw
            msgs.append(bytes(m))
        msgs.append(_message("/vpcalib/frame", int(seq), (float(t_s), "d"), str(chord), float(u), str(kind)))
        return self._head + b"".join(struct.pack(">i", len(m)) + m for m in msgs)


def build_bundle(quats: np.ndarray, offsets_m: np.ndarray, *, seq: int, t_s: float, chord: str, u: float,
                 kind: str = "tick") -> bytes:
    """One VMC bundle (bytes) for quaternions (16, 4) and offsets (16, 3) (see :class:`VmcEncoder`)."""
    return VmcEncoder(offsets_m).encode(quats, seq=seq, t_s=t_s, chord=chord, u=u, kind=kind)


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


__all__ = ["VMC_PORT", "PALM_TO_UNITY", "bone_quaternions", "bone_offsets_m", "VmcEncoder", "build_bundle",
           "parse_bundle",
           "ROOT_BONE"]
