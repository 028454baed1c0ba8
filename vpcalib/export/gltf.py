"""glTF 2.0 (binary .glb) export: the hand as a skinned rig with its animation.

Nodes: ``LeftHand`` (root), per finger ``Left<Finger>Proximal`` >
``Intermediate`` > ``Distal`` > ``Left<Finger>Tip`` (names, translations and
rest rotations of :mod:`vpcalib.motion.rig`), and ``HandMesh``, a mesh of one
thin box per bone skinned to the 16 joints (so Blender's importer makes an
armature). Units: metres, in the neck frame (x along the neck from the nut,
y across the strings, z out of the fretboard; glTF's "+Y up" is not
imposed). The nodes' own TRS is the rest pose (joint angles zero, the palm
where it is in the first frame); the inverse bind matrices are that pose's.

One animation, ``"performance"``: the root's translation and rotation and
every joint's local rotation, one key per frame at the frames file's times
(LINEAR; quaternions x, y, z, w with consecutive keys on one hemisphere).
Written with ``pygltflib``; checked by the Khronos glTF validator in the tests.
"""
from __future__ import annotations

import os

import numpy as np

from vpcalib.core.io import atomic_write_bytes
from vpcalib.export.frames import FrameData
from vpcalib.motion.rig import FINGERS, JOINT_BONES, PHALANGES, ROOT_BONE, rest_translations

#: Half-width of each bone's box, m.
BONE_HALF_WIDTH_M = 0.004


def _quats(m: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat().reshape(m.shape[:-2] + (4,))
    return q


def _hemisphere(q: np.ndarray) -> np.ndarray:
    """Flip signs along axis 0 so that consecutive keys have q_k · q_{k-1} >= 0."""
    q = q.copy()
    for k in range(1, q.shape[0]):
        flip = np.sum(q[k] * q[k - 1], axis=-1) < 0
        q[k][flip] *= -1.0
    return q


def _trs(t, r):
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def _box(length: float, w: float):
    x0, x1 = 0.0, length
    v = np.array([[x, y, z] for x in (x0, x1) for y in (-w, w) for z in (-w, w)])
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
         (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return v, np.array(f)


def glb_bytes(fd: FrameData) -> bytes:
    """The .glb file of ``fd``."""
    import pygltflib as g

    tr = rest_translations(fd.hand)
    rest_rot = fd.rest_rotations()
    root_rot = fd.root_rotations()
    joint_rot = fd.joint_rotations()

    names = [ROOT_BONE] + list(JOINT_BONES) + [f"Left{f}Tip" for f in FINGERS]
    idx = {n: k for k, n in enumerate(names)}
    trans = {ROOT_BONE: fd.palm[0, :3] / 1000.0}
    rots = {ROOT_BONE: root_rot[0]}
    for k, n in enumerate(JOINT_BONES):
        trans[n] = tr[n] / 1000.0
        rots[n] = rest_rot[k]
    for f in FINGERS:
        trans[f"Left{f}Tip"] = tr[f"Left{f}Tip"] / 1000.0
        rots[f"Left{f}Tip"] = np.eye(3)
    children = {n: [] for n in names}
    for f in FINGERS:
        chain = [ROOT_BONE] + [f"Left{f}{p}" for p in PHALANGES] + [f"Left{f}Tip"]
        for parent, child in zip(chain[:-1], chain[1:]):
            children[parent].append(idx[child])
    parent_of = {c: p for p in names for c in (names[i] for i in children[p])}

    world = {}
    for n in names:  # parents come first in `names`
        local = _trs(trans[n], rots[n])
        world[n] = local if n == ROOT_BONE else world[parent_of[n]] @ local

    blob = bytearray()
    views, accessors = [], []

    def add(arr: np.ndarray, ctype: int, atype: str, target=None, minmax=False):
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=int(arr.shape[0]), type=atype)
        if minmax:
            flat = arr.reshape(arr.shape[0], -1)
            acc.min = [float(v) for v in flat.min(axis=0)]
            acc.max = [float(v) for v in flat.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    # skinned mesh: one box per joint bone, weight 1 to it
    joints = [ROOT_BONE] + list(JOINT_BONES)
    pos, jnt, faces = [], [], []
    for j, n in enumerate(joints):
        if n == ROOT_BONE:
            continue
        child = [names[i] for i in children[n]][0]
        v, f = _box(float(np.linalg.norm(trans[child])), BONE_HALF_WIDTH_M)
        vw = (world[n] @ np.c_[v, np.ones(len(v))].T).T[:, :3]
        faces.append(f + sum(len(p) for p in pos))
        pos.append(vw)
        jnt.append(np.full(len(v), j))
    pos = np.concatenate(pos).astype(np.float32)
    jnt = np.concatenate(jnt)
    joints0 = np.zeros((len(jnt), 4), np.uint8)
    joints0[:, 0] = jnt
    weights0 = np.zeros((len(jnt), 4), np.float32)
    weights0[:, 0] = 1.0
    a_pos = add(pos, g.FLOAT, g.VEC3, g.ARRAY_BUFFER, minmax=True)
    a_j = add(joints0, g.UNSIGNED_BYTE, g.VEC4, g.ARRAY_BUFFER)
    a_w = add(weights0, g.FLOAT, g.VEC4, g.ARRAY_BUFFER)
    a_i = add(np.concatenate(faces).reshape(-1).astype(np.uint16), g.UNSIGNED_SHORT, g.SCALAR,
              g.ELEMENT_ARRAY_BUFFER)
    # column-major 4x4 inverse bind matrices
    ibm = np.stack([np.linalg.inv(world[n]).T.reshape(16) for n in joints]).astype(np.float32)
    a_ibm = add(ibm, g.FLOAT, g.MAT4)

    # animation
    a_t = add(fd.t_s.astype(np.float32), g.FLOAT, g.SCALAR, minmax=True)
    samplers, channels = [], []

    def channel(node: str, path: str, values: np.ndarray, atype: str):
        samplers.append(g.AnimationSampler(input=a_t, output=add(values.astype(np.float32), g.FLOAT, atype),
                                           interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=idx[node], path=path)))

    channel(ROOT_BONE, "translation", fd.palm[:, :3] / 1000.0, g.VEC3)
    channel(ROOT_BONE, "rotation", _hemisphere(_quats(root_rot)), g.VEC4)
    q = _hemisphere(_quats(joint_rot))
    for k, n in enumerate(JOINT_BONES):
        channel(n, "rotation", q[:, k], g.VEC4)

    nodes = [g.Node(name=n, translation=[float(x) for x in trans[n]],
                    rotation=[float(x) for x in _quats(rots[n][None])[0]],
                    children=children[n] or None) for n in names]
    nodes.append(g.Node(name="HandMesh", mesh=0, skin=0))
    mesh = g.Mesh(name="HandMesh", primitives=[g.Primitive(
        attributes=g.Attributes(POSITION=a_pos, JOINTS_0=a_j, WEIGHTS_0=a_w), indices=a_i, mode=g.TRIANGLES)])
    gl = g.GLTF2(
        asset=g.Asset(version="2.0", generator="vpcalib export"),
        scene=0, scenes=[g.Scene(name="hand", nodes=[idx[ROOT_BONE], len(nodes) - 1])],
        nodes=nodes, meshes=[mesh],
        skins=[g.Skin(name="LeftHandRig", joints=[idx[n] for n in joints], skeleton=idx[ROOT_BONE],
                      inverseBindMatrices=a_ibm)],
        animations=[g.Animation(name="performance", samplers=samplers, channels=channels)],
        accessors=accessors, bufferViews=views, buffers=[g.Buffer(byteLength=len(blob))])
    gl.set_binary_blob(bytes(blob))
    return b"".join(gl.save_to_bytes())


def write_glb(fd: FrameData, path: str | os.PathLike) -> None:
    """Write ``fd`` as a binary glTF 2.0 file (atomically)."""
    atomic_write_bytes(path, glb_bytes(fd))


__all__ = ["BONE_HALF_WIDTH_M", "glb_bytes", "write_glb"]
