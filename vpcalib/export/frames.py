"""A frames file as arrays, and the rig's rotations per frame (shared by the exporters).

The rig is :mod:`vpcalib.motion.rig` (bone names, rest pose, local
rotations); the frames file must carry ``"hand"`` (written by
``vpcalib animate`` since the live stage) or a hand is passed in.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, normalise_angles
from vpcalib.core.io import read_json
from vpcalib.motion.rig import local_rotations, palm_matrices


@dataclass(frozen=True)
class FrameData:
    """Frames as arrays.

    Attributes
    ----------
    fps : float
    t_s : (n,) frame times, s.
    a : (n, 5, 4) normalised angles.
    palm : (n, 6) palm pose: wrist (mm, neck frame), rotation vector (rad).
    chords : tuple of n str
    hand : HandGeometry
    """

    fps: float
    t_s: np.ndarray
    a: np.ndarray
    palm: np.ndarray
    chords: tuple
    hand: HandGeometry

    @property
    def n(self) -> int:
        return int(self.t_s.shape[0])

    def joint_rotations(self) -> np.ndarray:
        """(n, 15, 3, 3) local rotations of :data:`~vpcalib.motion.rig.JOINT_BONES`."""
        return local_rotations(self.a, self.hand)

    def root_rotations(self) -> np.ndarray:
        """(n, 3, 3) palm-to-neck rotations (the LeftHand bone in the neck frame)."""
        return palm_matrices(self.palm)

    def rest_rotations(self) -> np.ndarray:
        """(15, 3, 3) local rotations at the rest pose (every joint angle zero)."""
        a0 = np.asarray(normalise_angles(np.zeros((5, 4)), self.hand))
        return local_rotations(a0, self.hand)


def frames_from_json(doc: dict, hand: HandGeometry | None = None, path: str = "<frames>") -> FrameData:
    """Arrays from a parsed frames file (validated by the caller)."""
    if hand is None:
        if "hand" not in doc:
            raise InputError("the frames file has no hand (bone lengths, ranges of motion)", path=path,
                             field="$.hand", fix="write it again with this vpcalib's animate --frames-out")
        hand = HandGeometry.from_json(doc["hand"])
    fr = doc["frames"]
    return FrameData(fps=float(doc["fps"]), t_s=np.array([f["t"] for f in fr], dtype=float),
                     a=np.array([f["a"] for f in fr], dtype=float),
                     palm=np.array([f["palm"]["position_mm"] + f["palm"]["rotvec_rad"] for f in fr], dtype=float),
                     chords=tuple(f["chord"] for f in fr), hand=hand)


def load_frames(path: str | os.PathLike, hand: HandGeometry | None = None) -> FrameData:
    """Read and validate a frames file (data_schema/frames.schema.json)."""
    return frames_from_json(read_json(path, "frames"), hand, path=str(path))


__all__ = ["FrameData", "frames_from_json", "load_frames"]
