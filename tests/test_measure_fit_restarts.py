"""The second round's restarts of the per-photo fit (issue 17: PA-MPJPE from one view).

From one view the hand's depth is pinned only by its perspective; a fit started at
the wrong depth can end there with its fingers bent to make up for it.
:func:`vpcalib.measure.photo_fit.restart_points` restarts from the palm nearer and
farther along its line of sight, from nearly straight fingers and from the palm's mirror
pose (its plane tilted the other way); the cheapest end is kept.
"""
from dataclasses import replace

import numpy as np
import pytest

from vpcalib import measure as F
from vpcalib.core._jax import jnp
from vpcalib.core.hand import forward_kinematics, hand_from_length
from vpcalib.measure.photo_fit import RESTART_DEPTHS, RESTART_FLEXION, mirror_palm_pose, restart_points
from vpcalib.measure.starts import PALM_PLANE_LANDMARKS
from vpcalib.photos.camera_model import CameraModel

K = np.array([[1100.0, 0.0, 639.5], [0.0, 1100.0, 479.5], [0.0, 0.0, 1.0]])


def _rot(rv):
    import cv2

    return cv2.Rodrigues(np.asarray(rv, float))[0]


def _pa_mpjpe_mm(pred, true) -> float:
    """Mean per-joint error (mm) after the best similarity transform of pred onto true (Umeyama),
    as scripts/bench_real.py computes it."""
    p, t = pred - pred.mean(0), true - true.mean(0)
    u, sv, vt = np.linalg.svd(t.T @ p)
    dm = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    scale = float(np.trace(np.diag(sv) @ dm) / np.sum(p ** 2))
    return float(np.mean(np.linalg.norm(scale * p @ (u @ dm @ vt).T - t, axis=1)))


def _hands(rng, n: int, hand) -> list:
    """``n`` synthetic hands' 21 landmarks (camera frame, mm), drawn as scripts/bench_real.py's
    3D check draws them."""
    out = []
    for _ in range(n):
        a = rng.uniform(0.15, 0.6, (5, 4))
        palm = np.array([rng.normal(0, 30), rng.normal(0, 30), rng.uniform(400, 600), *rng.normal(0, 0.3, 3)])
        out.append(np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), hand)))
    return out


def _noisy(truth, pct: float, rng, prior_scale: float = 1.0) -> tuple[list, F.FitOptions]:
    """The hands' pixels in ``K`` with Gaussian noise of a mean 2D error of ``pct`` % of each box
    diagonal, and the fit's options at their median noise, as the bench's 3D check makes them."""
    inputs, sigmas = [], []
    for lm in truth:
        px = lm[:, :2] / lm[:, 2:] * K[0, 0] + K[:2, 2]
        sigma = pct / 100 * float(np.linalg.norm(px.max(0) - px.min(0))) / np.sqrt(np.pi / 2)
        inputs.append(F.PhotoInput(px + rng.normal(0, sigma, px.shape), np.ones(21), prior_scale=prior_scale))
        sigmas.append(pct / 100 * float(np.linalg.norm(np.ptp(inputs[-1].observed_px, 0))) / np.sqrt(np.pi / 2))
    s = float(np.median(sigmas))
    return inputs, F.FitOptions(sigma_px=s, robust_scale_px=2.5 * s, warmup_scale_px=8.0 * s)


def test_restart_points_move_the_palm_along_its_line_of_sight():
    rng = np.random.default_rng(3)
    y = np.concatenate([rng.uniform(0.1, 0.9, 20), [12.0, -30.0, 40.0, 0.2, -0.1, 0.3]])
    r, t = _rot([0.3, -0.2, 0.1]), np.array([5.0, 20.0, 450.0])
    cam, hand = CameraModel.from_arrays(K), hand_from_length()
    p = F.PhotoInput(_project(y, hand, r, t), np.ones(21), r_nc=r, t_nc_mm=t)
    starts = restart_points(y, p, hand, cam)
    assert len(starts) == len(RESTART_DEPTHS) + 2      # the last: the palm's mirror pose
    np.testing.assert_array_equal(starts[-1][:20], y[:20])
    starts = starts[:-1]
    origin = r @ y[20:23] + t                       # the palm's origin in the camera frame
    for s, z in zip(RESTART_DEPTHS, starts):
        np.testing.assert_allclose(r @ z[20:23] + t, s * origin, atol=1e-9)
        np.testing.assert_array_equal(z[:20], y[:20])       # angles and palm rotation kept
        np.testing.assert_array_equal(z[23:], y[23:])
    a0, a1 = y[:20].reshape(5, 4), starts[-1][:20].reshape(5, 4)
    np.testing.assert_array_equal(a1[:, 1:], RESTART_FLEXION)
    np.testing.assert_array_equal(a1[:, 0], a0[:, 0])            # abductions kept
    np.testing.assert_array_equal(starts[-1][20:], y[20:])
    # without a neck the palm pose is in the camera frame
    q = F.PhotoInput(_project(y, hand, np.eye(3), np.zeros(3)), np.ones(21))
    np.testing.assert_allclose(restart_points(y, q, hand, cam)[0][20:23], RESTART_DEPTHS[0] * y[20:23])
    # fewer than 4 palm landmarks seen: no mirror pose, the other restarts stay
    w = np.ones(21)
    w[[5, 9]] = 0.0
    assert len(restart_points(y, replace(p, weight=w), hand, cam)) == len(RESTART_DEPTHS) + 1


def _project(y, hand, r, t):
    """(21, 2) px of the hand ``y`` through the neck->camera pose ``r, t`` and ``K``."""
    x = np.asarray(forward_kinematics(jnp.asarray(y[:20].reshape(5, 4)), jnp.asarray(y[20:]), hand)) @ r.T + t
    return x[:, :2] / x[:, 2:] * K[0, 0] + K[:2, 2]


def test_mirror_palm_pose_tilts_the_palm_plane_the_other_way():
    """On exact landmarks of a tilted palm, the mirror pose puts the palm plane landmarks on
    nearly the same pixels with another rotation, and its own mirror is the original pose."""
    import cv2

    cam, hand = CameraModel.from_arrays(K), hand_from_length()
    y = np.concatenate([np.full(20, 0.4), [10.0, -20.0, 480.0, 0.5, 0.4, 0.1]])
    p = F.PhotoInput(_project(y, hand, np.eye(3), np.zeros(3)), np.ones(21))
    palm = mirror_palm_pose(y, p, hand, cam)
    z = np.concatenate([y[:20], palm])
    idx = list(PALM_PLANE_LANDMARKS)
    # up to perspective: the mirror ambiguity is exact for an affine camera only
    span = np.linalg.norm(np.ptp(p.observed_px[idx], 0))
    err = np.linalg.norm(_project(z, hand, np.eye(3), np.zeros(3))[idx] - p.observed_px[idx], axis=1)
    assert np.max(err) < 0.05 * span
    r0, r1 = cv2.Rodrigues(y[23:])[0], cv2.Rodrigues(palm[3:])[0]
    assert np.degrees(np.arccos(np.clip((np.trace(r0.T @ r1) - 1) / 2, -1, 1))) > 10.0
    np.testing.assert_allclose(mirror_palm_pose(z, p, hand, cam), y[20:], atol=1e-3)


@pytest.mark.slow
def test_restarts_lower_the_one_view_pa_mpjpe():
    """scripts/bench_real.py's 3D check (the first 24 of its synthetic hands, one view, known camera
    and hand, 2D noise of a mean 4.6 % of the box diagonal, the detector's first pass): the
    restarts end no costlier than the fit without them, at least one much cheaper, and the mean
    PA-MPJPE lower (measured 9.2 -> 8.9 mm)."""
    cam, hand = CameraModel.from_arrays(K), hand_from_length()
    rng = np.random.default_rng(0)
    truth = _hands(rng, 24, hand)
    # the 1 % and 2.5 % draws only advance the generator as the bench's do (with 24 hands), so the
    # 4.6 % inputs the loop leaves are those of `bench_real.py --only-3d --hands-3d 24 --noise-pct
    # 4.6 X` (by default the bench measures the level on the real hand photos: 4.61 %)
    for pct in (1.0, 2.5, 4.6):
        inputs, opts = _noisy(truth, pct, rng)
    without = F.fit_many(inputs, hand, cam, opts, restarts=False)
    with_ = F.fit_many(inputs, hand, cam, opts)
    assert not any(isinstance(f, str) for f in without + with_)
    c0, c1 = np.array([f.cost for f in without]), np.array([f.cost for f in with_])
    assert np.all(c1 <= c0 + 1e-6)
    assert np.max(c0 - c1) > 5.0            # a fit stuck in a costlier minimum, freed
    e0 = [_pa_mpjpe_mm(np.asarray(f.landmarks_cam_mm), t) for f, t in zip(without, truth)]
    e1 = [_pa_mpjpe_mm(np.asarray(f.landmarks_cam_mm), t) for f, t in zip(with_, truth)]
    assert np.mean(e1) < np.mean(e0) - 0.2


@pytest.mark.slow
def test_one_view_pa_mpjpe_at_the_detectors_noise_held_out():
    """Issue 17's 3D goal, PA-MPJPE <= 8 mm from one view with a known camera, on 96 hands no
    choice saw (seed 11; the detector's prior, ``folder.DETECTOR_PRIOR_SIGMA``, was chosen on seed 0 of
    ``bench_real.py --only-3d`` and checked on seeds 1-5), drawn as the bench draws them, fitted as
    ``vpcalib measure`` fits detector landmarks (their angle prior), with 2D noise at the level of
    the points measure fits: a mean 4.14 % of the box diagonal, what its TTA points are off by on
    the real hand photos (``bench_real.py``'s ``detector_noise_pct``)."""
    from vpcalib.measure.folder import detector_prior_scale

    cam, hand = CameraModel.from_arrays(K), hand_from_length()
    rng = np.random.default_rng(11)
    truth = _hands(rng, 96, hand)
    inputs, opts = _noisy(truth, 4.14, rng, prior_scale=detector_prior_scale())
    fits = F.fit_many(inputs, hand, cam, opts)
    e = [_pa_mpjpe_mm(np.asarray(f.landmarks_cam_mm), t) for f, t in zip(fits, truth) if not isinstance(f, str)]
    refused = [f for f in fits if isinstance(f, str)]
    assert len(refused) <= 3 and all(refused)          # a refused hand says why
    print(f"PA-MPJPE median {np.median(e):.2f} mm, mean {np.mean(e):.2f} mm, {len(e)}/96 fitted")
    assert np.median(e) <= 8.0
