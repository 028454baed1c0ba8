"""Kinematics and neck geometry against hand-computed cases."""
import numpy as np
import pytest

from vpcalib.core._jax import jnp
from vpcalib.core.hand import (
    FINGER_SPLAY_DEG,
    R_NOMINAL,
    ROM_DEG,
    angles_rad,
    forward_kinematics,
    hand_from_length,
    landmarks_palm,
    normalise_angles,
    rotation_matrix,
)
from vpcalib.core.neck import NeckGeometry


def _a_for(deg):
    """Normalised a for angles in degrees (5, 4)."""
    lo, hi = ROM_DEG[..., 0], ROM_DEG[..., 1]
    return (np.asarray(deg, float) - lo) / (hi - lo)


def test_straight_fingers_point_along_their_splay(hand):
    a = _a_for(np.zeros((5, 4)))
    lm = np.asarray(landmarks_palm(jnp.asarray(a), hand))
    seg, base = np.asarray(hand.segments_mm), np.asarray(hand.bases_mm)
    for i in range(1, 5):
        ang = np.radians(FINGER_SPLAY_DEG[i - 1])
        direction = np.array([np.cos(ang), np.sin(ang), 0.0])
        tip = base[i] + seg[i].sum() * direction
        np.testing.assert_allclose(lm[4 * i + 4], tip, atol=1e-9)
        np.testing.assert_allclose(lm[4 * i + 2], base[i] + seg[i, 0] * direction, atol=1e-9)
        np.testing.assert_allclose(lm[4 * i + 1], base[i], atol=1e-12)
    np.testing.assert_allclose(lm[0], 0.0, atol=1e-12)


def test_mcp_at_90_deg_points_the_finger_palmar(hand):
    deg = np.zeros((5, 4))
    deg[2, 1] = 90.0  # middle MCP flexed 90 degrees, PIP and DIP straight
    lm = np.asarray(landmarks_palm(jnp.asarray(_a_for(deg)), hand))
    seg, base = np.asarray(hand.segments_mm), np.asarray(hand.bases_mm)
    np.testing.assert_allclose(lm[12], base[2] + np.array([0, 0, seg[2].sum()]), atol=1e-9)
    # PIP 90 as well: the middle and distal segments fold back along -u
    deg[2, 2] = 90.0
    lm = np.asarray(landmarks_palm(jnp.asarray(_a_for(deg)), hand))
    expect = base[2] + np.array([-(seg[2, 1] + seg[2, 2]), 0, seg[2, 0]])
    np.testing.assert_allclose(lm[12], expect, atol=1e-9)


def test_neck_frame_is_rigid_transform_of_palm_frame(hand):
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (5, 4))
    palm = np.array([30.0, 90.0, -80.0, 0.1, -0.2, 0.3])
    lm = np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), hand))
    local = np.asarray(landmarks_palm(jnp.asarray(a), hand))
    from scipy.spatial.transform import Rotation
    rot = Rotation.from_rotvec(palm[3:]).as_matrix() @ R_NOMINAL
    np.testing.assert_allclose(lm, palm[:3] + local @ rot.T, atol=1e-9)
    # segment lengths are preserved
    d = np.linalg.norm(lm[6] - lm[5])
    assert d == pytest.approx(float(hand.segments_mm[1, 0]), abs=1e-9)


def test_rotation_matrix_is_rodrigues_and_smooth_at_zero():
    from scipy.spatial.transform import Rotation
    r = np.array([0.3, -0.5, 0.2])
    np.testing.assert_allclose(np.asarray(rotation_matrix(jnp.asarray(r))),
                               Rotation.from_rotvec(r).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(np.asarray(rotation_matrix(jnp.zeros(3))), np.eye(3), atol=1e-15)
    import jax
    g = jax.jacfwd(rotation_matrix)(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))


def test_angle_normalisation_roundtrip(hand):
    a = np.random.default_rng(1).uniform(0, 1, (5, 4))
    th = angles_rad(jnp.asarray(a), hand)
    np.testing.assert_allclose(np.asarray(normalise_angles(th, hand)), a, atol=1e-12)
    assert float(th[1, 1]) == pytest.approx(np.radians(-20 + a[1, 1] * 110), abs=1e-12)


def test_segment_lengths_follow_buryanov_ratios():
    h = hand_from_length(200.0)
    assert float(h.segments_mm[2, 0]) == pytest.approx(0.277 * 200.0)
    assert float(h.segments_mm[0, 2]) == pytest.approx(0.158 * 200.0)
    with pytest.raises(ValueError, match="hand_length_mm"):
        hand_from_length(-1.0)


def test_neck_geometry():
    neck = NeckGeometry(scale_length_mm=650.0)
    assert float(neck.fret_x(12)) == pytest.approx(325.0)
    assert float(neck.fret_x(0)) == 0.0
    x1, x2 = float(neck.fret_x(1)), float(neck.fret_x(2))
    assert float(neck.press_x(2)) == pytest.approx(x2 - 0.3 * (x2 - x1))
    assert float(neck.string_y(0, 0.0)) == pytest.approx(-17.5)
    assert float(neck.string_y(5, 650.0)) == pytest.approx(26.0)
    t = neck.target(5, 3)
    assert t.shape == (3,) and t[2] == 0.0
    with pytest.raises(ValueError, match="behind_fret"):
        NeckGeometry(behind_fret=1.5)
