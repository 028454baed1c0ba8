"""The animation as files other tools open: glTF 2.0 (skinned rig) and BVH.

* ``frames``  read a frames file (``vpcalib animate --frames-out``) into arrays, rest pose, joint rotations
* ``gltf``    a binary glTF (.glb): joints, a skinned mesh, one rotation per joint per frame
* ``bvh``     a BVH file: the same joints, Euler angles (ZXY) per joint per frame
"""
from vpcalib.core._lazy import attach as _attach

_EXPORTS = {
    "FrameData": "frames",
    "load_frames": "frames",
    "frames_from_json": "frames",
    "write_glb": "gltf",
    "write_bvh": "bvh",
    "BVH_CHANNELS": "bvh",
}
__getattr__, __dir__, __all__ = _attach(__name__, _EXPORTS)
