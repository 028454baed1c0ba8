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
from vpcalib.core.io import read_json, validate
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
    k = 0
    try:
        t, a, palm, chords = [], [], [], []
        for k, f in enumerate(fr):
            t.append(float(f["t"]))
            a.append(np.asarray(f["a"], dtype=float).reshape(5, 4))
            palm.append(np.asarray(f["palm"]["position_mm"] + f["palm"]["rotvec_rad"], dtype=float).reshape(6))
            chords.append(str(f["chord"]))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"frame {k} is not a frame ({type(e).__name__}: {e})", path=path,
                         field=f"$.frames[{k}]", fix="write it with vpcalib animate --frames-out") from None
    t_s, a, palm = np.array(t), np.stack(a), np.stack(palm)
    if not (np.isfinite(t_s).all() and np.isfinite(a).all() and np.isfinite(palm).all()):
        raise InputError("a frame holds a non-finite number", path=path, field="$.frames")
    if t_s.size > 1 and not (np.diff(t_s) > 0).all():
        raise InputError("frame times do not increase", path=path, field="$.frames[*].t")
    return FrameData(fps=float(doc["fps"]), t_s=t_s, a=a, palm=palm, chords=tuple(chords), hand=hand)


def load_frames(path: str | os.PathLike, hand: HandGeometry | None = None) -> FrameData:
    """Read a frames file (data_schema/frames.schema.json).

    The schema is checked on the file with its first frame (jsonschema over
    thousands of frames of landmarks takes seconds); every frame's fields
    that the exporters use are then checked for shape and finiteness.
    """
    doc = read_json(path, None)
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise InputError("not a frames file (no frames)", path=str(path), field="$.frames",
                         fix="write it with vpcalib animate --frames-out")
    validate({**doc, "frames": doc["frames"][:1]}, "frames", path=path)
    return frames_from_json(doc, hand, path=str(path))


__all__ = ["FrameData", "frames_from_json", "load_frames"]
