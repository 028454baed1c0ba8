"""vpcalib export: glTF 2.0 and BVH of a frames file, re-read by independent readers.

* the .glb passes the Khronos glTF validator (its npm build, vendored in
  tests/vendor/gltf-validator, run with node) with no errors;
* the .glb parsed by hand (GLB chunks, JSON, numpy on the binary chunk; not
  pygltflib, which wrote it) and the .bvh parsed by the ``bvh`` package give
  the joint rotations and hinge angles of frames.json within 0.01°;
* the rig composes to the landmarks of the kinematic model.
"""
import json
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.hand import angles_rad, hand_from_length, landmarks_palm
from vpcalib.core.io import write_json
from vpcalib.export.frames import load_frames
from vpcalib.motion.rig import BONES, JOINT_BONES, chain_landmarks, local_rotations

VENDOR = Path(__file__).resolve().parent / "vendor"
TOL_DEG = 0.01


@pytest.fixture(scope="module")
def frames_file(tmp_path_factory):
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table
    from vpcalib.motion.animate import animate_progression, frames_to_json, paper_motion, parse_progression

    table = build_table(select(load_library("builtin"), ["C", "G", "Am"]), paper())
    prog = parse_progression("C:0.5 G:0.5 Am:0.4")
    frames, poses, _ = animate_progression(table, prog, 30)
    p = tmp_path_factory.mktemp("export") / "frames.json"
    write_json(p, frames_to_json(frames, prog, 30, paper_motion(), "test", hand=poses.hand), "frames")
    return p


def _read_glb(path):
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data)
    off, doc, binary = 12, None, None
    while off < len(data):
        clen, ctype = struct.unpack_from("<I4s", data, off)
        chunk = data[off + 8: off + 8 + clen]
        if ctype == b"JSON":
            doc = json.loads(chunk)
        elif ctype == b"BIN\x00":
            binary = chunk
        off += 8 + clen
    sizes = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}
    dtypes = {5126: np.float32, 5121: np.uint8, 5123: np.uint16}

    def accessor(k):
        a = doc["accessors"][k]
        v = doc["bufferViews"][a["bufferView"]]
        dt = np.dtype(dtypes[a["componentType"]])
        n = a["count"] * sizes[a["type"]]
        arr = np.frombuffer(binary, dtype=dt, count=n, offset=v.get("byteOffset", 0) + a.get("byteOffset", 0))
        return arr.reshape(a["count"], sizes[a["type"]]) if sizes[a["type"]] > 1 else arr

    return doc, accessor


def _qangle_deg(q1, q2):
    """Angle (deg) between rotations given as (x, y, z, w) quaternions, (..., 4)."""
    from scipy.spatial.transform import Rotation

    r = Rotation.from_quat(q1.reshape(-1, 4)).inv() * Rotation.from_quat(q2.reshape(-1, 4))
    return np.degrees(r.magnitude())


def test_rig_composes_to_the_kinematic_landmarks():
    hand = hand_from_length(171.0)
    a = np.random.default_rng(3).uniform(0, 1, (4, 5, 4))
    got = chain_landmarks(local_rotations(a, hand), hand)
    ref = np.stack([np.asarray(landmarks_palm(x, hand)) for x in a])
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_glb_passes_the_khronos_validator(frames_file, tmp_path):
    node = shutil.which("node")
    if node is None:
        pytest.fail("node is not installed (apt-get install nodejs): the glTF validator needs it")
    out = tmp_path / "hand.glb"
    assert main(["export", str(frames_file), "--out", str(out)]) == 0
    r = subprocess.run([node, str(VENDOR / "validate_gltf.js"), str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    issues = report["issues"]
    errors = [m for m in issues["messages"] if m["severity"] == 0]
    assert issues["numErrors"] == 0, errors
    assert issues["numWarnings"] == 0, issues["messages"]
    info = report["info"]
    assert info["animationCount"] == 1 and info["hasSkins"] and info["totalTriangleCount"] == 15 * 12


def test_glb_reread_gives_the_frames_joint_angles(frames_file, tmp_path):
    out = tmp_path / "hand.glb"
    assert main(["export", str(frames_file), "--out", str(out)]) == 0
    doc, acc = _read_glb(out)
    fd = load_frames(frames_file)
    names = [n["name"] for n in doc["nodes"]]
    assert set(BONES) <= set(names)
    anim = doc["animations"][0]
    times = acc(anim["samplers"][0]["input"])
    np.testing.assert_allclose(times, fd.t_s, atol=1e-6)  # one key per frame, frame rate kept
    rot = {}
    for ch in anim["channels"]:
        if ch["target"]["path"] == "rotation":
            rot[names[ch["target"]["node"]]] = acc(anim["samplers"][ch["sampler"]]["output"]).astype(float)
    assert set(rot) == set(BONES)
    from scipy.spatial.transform import Rotation

    expect = local_rotations(fd.a, fd.hand)  # (n, 15, 3, 3)
    th_deg = np.degrees(np.asarray(angles_rad(fd.a, fd.hand)))
    worst = 0.0
    for k, name in enumerate(JOINT_BONES):
        q_exp = Rotation.from_matrix(expect[:, k]).as_quat()
        worst = max(worst, float(_qangle_deg(rot[name], q_exp).max()))
        if not name.endswith("Proximal"):  # a hinge about -v: q = (0, -sin(θ/2), 0, cos(θ/2))
            q = rot[name]
            hinge = np.degrees(2 * np.arctan2(-q[:, 1], q[:, 3]))
            f, j = divmod(k, 3)
            np.testing.assert_allclose(hinge, th_deg[:, f, j + 1], atol=TOL_DEG)
    assert worst <= TOL_DEG, worst
    q_root = Rotation.from_matrix(fd.root_rotations()).as_quat()
    assert _qangle_deg(rot["LeftHand"], q_root).max() <= TOL_DEG


def test_bvh_reread_gives_the_frames_joint_angles(frames_file, tmp_path):
    from bvh import Bvh
    from scipy.spatial.transform import Rotation

    out = tmp_path / "hand.bvh"
    assert main(["export", str(frames_file), "--out", str(out)]) == 0
    mocap = Bvh(out.read_text())
    fd = load_frames(frames_file)
    assert mocap.nframes == fd.n
    assert abs(mocap.frame_time - 1.0 / fd.fps) < 1e-9
    assert set(mocap.get_joints_names()) == set(BONES)
    expect = local_rotations(fd.a, fd.hand)
    th_deg = np.degrees(np.asarray(angles_rad(fd.a, fd.hand)))
    chans = ["Zrotation", "Xrotation", "Yrotation"]
    for k, name in enumerate(JOINT_BONES):
        assert mocap.joint_channels(name) == chans
        e = np.array([mocap.frame_joint_channels(i, name, chans) for i in range(fd.n)], dtype=float)
        got = Rotation.from_euler("ZXY", e, degrees=True)
        assert np.degrees((got.inv() * Rotation.from_matrix(expect[:, k])).magnitude()).max() <= TOL_DEG
        f, j = divmod(k, 3)
        if j > 0:  # hinge joints: Y = -flexion, nothing else
            np.testing.assert_allclose(-e[:, 2], th_deg[:, f, j + 1], atol=TOL_DEG)
            np.testing.assert_allclose(e[:, :2], 0.0, atol=TOL_DEG)
    root = np.array([mocap.frame_joint_channels(i, "LeftHand", ["Xposition", "Yposition", "Zposition"])
                     for i in range(fd.n)], dtype=float)
    np.testing.assert_allclose(root, fd.palm[:, :3], atol=1e-5)


def test_export_refuses_unknown_format_and_missing_hand(frames_file, tmp_path, capsys):
    assert main(["export", str(frames_file), "--out", str(tmp_path / "hand.fbx")]) == 2
    assert ".glb" in capsys.readouterr().err
    doc = json.loads(Path(frames_file).read_text())
    del doc["hand"]
    p = tmp_path / "old.json"
    p.write_text(json.dumps(doc))
    assert main(["export", str(p), "--out", str(tmp_path / "hand.bvh")]) == 2
    assert "hand" in capsys.readouterr().err
    assert not (tmp_path / "hand.bvh").exists()
    doc = json.loads(Path(frames_file).read_text())
    doc["frames"][3]["a"] = [[0.5] * 4] * 4  # 4 fingers
    p.write_text(json.dumps(doc))
    assert main(["export", str(p), "--out", str(tmp_path / "hand.glb")]) == 2
    assert "frames[3]" in capsys.readouterr().err
    assert not (tmp_path / "hand.glb").exists()
