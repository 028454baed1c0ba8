"""BVH (Biovision hierarchy) export of the hand's animation.

Hierarchy: ``ROOT LeftHand`` (6 channels: position then rotation), then per
finger ``JOINT Left<Finger>Proximal`` > ``Intermediate`` > ``Distal`` >
``End Site`` (3 rotation channels each), bone names and translations of
:mod:`vpcalib.motion.rig`. Units: mm, in the neck frame (x along the neck
from the nut, y across the strings from the 6th to the 1st, z out of the
fretboard). Every joint writes one rotation per frame as Euler angles in
degrees, channel order ``Zrotation Xrotation Yrotation`` (R = Rz · Rx · Ry,
the usual mocap order): the joint's local rotation of the rig, so for a
finger's Proximal Z = splay + abduction and Y = −MCP flexion, for
Intermediate / Distal Y = −flexion. ``Frame Time`` is 1 / fps of the frames
file. With all channels zero every bone lies along the palm's distal axis
(BVH has no rest rotations); the rig's rest pose (joint angles zero) has
the splay in the Proximal Z channels.
"""
from __future__ import annotations

import os

import numpy as np

from vpcalib.core.io import atomic_write_bytes
from vpcalib.export.frames import FrameData
from vpcalib.motion.rig import FINGERS, PHALANGES, ROOT_BONE, rest_translations

BVH_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
EULER_ORDER = "ZXY"  # scipy intrinsic: R = Rz Rx Ry


def euler_zxy_deg(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) angles (Z, X, Y) in degrees, R = Rz Rx Ry."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(m.reshape(-1, 3, 3)).as_euler(EULER_ORDER, degrees=True).reshape(m.shape[:-2] + (3,))


def bvh_text(fd: FrameData) -> str:
    """The BVH file of ``fd`` as text."""
    tr = rest_translations(fd.hand)
    lines = ["HIERARCHY", f"ROOT {ROOT_BONE}", "{", "  OFFSET 0.000000 0.000000 0.000000",
             "  CHANNELS 6 Xposition Yposition Zposition " + " ".join(BVH_CHANNELS)]
    for f in FINGERS:
        ind = "  "
        for p in PHALANGES:
            name = f"Left{f}{p}"
            o = tr[name]
            lines += [f"{ind}JOINT {name}", f"{ind}{{", f"{ind}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}",
                      f"{ind}  CHANNELS 3 " + " ".join(BVH_CHANNELS)]
            ind += "  "
        o = tr[f"Left{f}Tip"]
        lines += [f"{ind}End Site", f"{ind}{{", f"{ind}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}", f"{ind}}}"]
        for _ in PHALANGES:
            ind = ind[:-2]
            lines.append(f"{ind}}}")
    lines.append("}")
    root = euler_zxy_deg(fd.root_rotations())                  # (n, 3)
    joints = euler_zxy_deg(fd.joint_rotations())               # (n, 15, 3)
    data = np.concatenate([fd.palm[:, :3], root, joints.reshape(fd.n, -1)], axis=1)
    lines += ["MOTION", f"Frames: {fd.n}", f"Frame Time: {1.0 / fd.fps:.9f}"]
    body = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in data)
    return "\n".join(lines) + "\n" + body + "\n"


def write_bvh(fd: FrameData, path: str | os.PathLike) -> None:
    """Write ``fd`` as BVH (atomically)."""
    atomic_write_bytes(path, bvh_text(fd).encode())


__all__ = ["BVH_CHANNELS", "EULER_ORDER", "euler_zxy_deg", "bvh_text", "write_bvh"]
