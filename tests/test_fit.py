"""Per-photo fit and joint segment-length fit on 2D points with known truth.

The photos here are made without images: the core's forward kinematics of
energy-minimum hands (true hand 178 mm, a few chords), moved by a chosen
neck->camera pose, projected with distortion by OpenCV, plus 1 px noise.
"""
import numpy as np
import pytest

from vpcalib import measure as F
from vpcalib.core._jax import jax, jnp
from vpcalib.core.hand import forward_kinematics, hand_from_length
from vpcalib.measure.residuals import robust_cost
from vpcalib.photos.camera_model import CameraModel, project_px

CHORDS = ("C", "G", "Am", "D", "E", "F", "A7", "Dm")
NOISE_PX = 1.0
K = np.array([[1150.0, 0.0, 640.0], [0.0, 1150.0, 480.0], [0.0, 0.0, 1.0]])
DIST = np.array([0.03, -0.02, 0.0005, -0.0003, 0.0])


def _lookat(c, target):
    z = target - c
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([1.0, 0.0, 0.0]), z)
    x /= np.linalg.norm(x)
    r = np.stack([x, np.cross(z, x), z])
    return r, -r @ c


@pytest.fixture(scope="module")
def truth(neck, paper_params, builtin_library):
    import cv2

    from vpcalib.core.chords import analyse, select, stack_targets
    from vpcalib.core.solve import minimize_batch

    hand = hand_from_length(178.0)
    pos = select(builtin_library, CHORDS)
    an = [analyse(p, neck) for p in pos]
    tg = stack_targets([x.targets for x in an])
    sol = jax.tree_util.tree_map(np.asarray, minimize_batch(paper_params, tg, hand))
    rng = np.random.default_rng(5)
    photos = []
    for n in range(len(pos)):
        lm = sol.landmarks_mm[n]
        c = lm.mean(0) + np.array([rng.normal(0, 40), 120 + rng.normal(0, 30), 400 + rng.normal(0, 30)])
        r, t = _lookat(c, lm.mean(0))
        px, _ = cv2.projectPoints(lm, cv2.Rodrigues(r)[0], t, K, DIST)
        px = px.reshape(21, 2)
        photos.append(dict(r=r, t=t, px=px, noisy=px + rng.normal(0, NOISE_PX, px.shape),
                           press=np.asarray(tg.press[n])))
    return dict(hand=hand, a=sol.a, palm=sol.palm, photos=photos, pos=pos)


@pytest.fixture(scope="module")
def camera():
    return CameraModel.from_arrays(K, DIST)


def _inputs(truth, neck=True, moved=None):
    out = []
    for k, p in enumerate(truth["photos"]):
        xy = p["noisy"].copy()
        if moved is not None:
            xy[moved[k]] += np.array([21.2, 21.2])       # 30 px away
        out.append(F.PhotoInput(xy, np.ones(21), p["r"] if neck else None, p["t"] if neck else None,
                                p["press"], 0.0))
    return out


def _angle_err_deg(a_fit, a_true, hand):
    span = np.degrees(np.asarray(hand.rom_rad[..., 1] - hand.rom_rad[..., 0]))
    return (np.asarray(a_fit) - np.asarray(a_true)) * span


@pytest.fixture(scope="module")
def fits_true_hand(truth, camera):
    return F.fit_many(_inputs(truth), truth["hand"], camera)


def test_projection_matches_opencv(camera):
    import cv2

    rng = np.random.default_rng(0)
    pts = rng.normal(0, 80, (50, 3)) + np.array([0, 0, 500.0])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, DIST)
    got = np.asarray(project_px(jnp.asarray(pts), camera))
    assert np.max(np.abs(got - ref.reshape(-1, 2))) < 1e-6
    rational = np.array([0.1, -0.05, 0.001, 0.002, 0.01, 0.05, -0.01, 0.002])
    ref2, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, rational)
    got2 = np.asarray(project_px(jnp.asarray(pts), CameraModel.from_arrays(K, rational)))
    assert np.max(np.abs(got2 - ref2.reshape(-1, 2))) < 1e-6


def test_cost_gradient_matches_finite_differences(truth, camera):
    p = _inputs(truth)[0]
    y = jnp.asarray(F.initial_guesses(p.observed_px, p.weight, truth["hand"], camera, p.r_nc, p.t_nc_mm)[0])
    opts = F.FitOptions()
    vg = jax.jit(jax.value_and_grad(lambda yy: robust_cost(yy, truth["hand"], p.obs(), camera, opts, True)))
    _, g = vg(y)
    rng = np.random.default_rng(3)
    eps = 1e-6
    for _ in range(4):   # directional derivatives along random directions, central differences
        d = jnp.asarray(rng.normal(size=26))
        fd = (vg(y + eps * d)[0] - vg(y - eps * d)[0]) / (2 * eps)
        assert abs(float(fd) - float(g @ d)) < 1e-5 * max(1.0, abs(float(fd)))


def test_angles_recovered_with_true_hand(truth, fits_true_hand):
    err = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(fits_true_hand)])
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms < 3.0, rms
    reproj = np.array([float(f.reproj_rms_px) for f in fits_true_hand])
    assert np.all(reproj < 2.0 * NOISE_PX) and np.all(reproj > 0.3 * NOISE_PX)


def test_covariance_is_calibrated(truth, fits_true_hand):
    # Standardised errors (a - a_true) / sd should have unit scale: the
    # covariance is a usable measurement weight, neither far too small nor large.
    z = []
    for k, f in enumerate(fits_true_hand):
        sd = np.sqrt(np.diag(f.a_cov))
        free = (truth["a"][k].ravel() > 0.01) & (truth["a"][k].ravel() < 0.99)  # interior DOFs
        z.append(((f.a.ravel() - truth["a"][k].ravel()) / sd)[free])
    z = np.concatenate(z)
    assert 0.5 < np.sqrt(np.mean(z ** 2)) < 2.0, np.sqrt(np.mean(z ** 2))
    for f in fits_true_hand:
        assert np.all(np.linalg.eigvalsh(f.cov) > 0)


def test_segment_lengths_fitted_jointly(truth, camera):
    start = hand_from_length(192.0)        # 8 % too long to start with
    res = F.fit_player(_inputs(truth), start, camera)
    ratio = np.asarray(res.hand.segments_mm) / np.asarray(truth["hand"].segments_mm)
    assert np.all(np.abs(ratio - 1.0) < 0.03), ratio
    base = np.linalg.norm(res.hand.bases_mm, axis=1) / np.linalg.norm(truth["hand"].bases_mm, axis=1)
    assert np.all(np.abs(base - 1.0) < 0.03), base
    err = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(res.fits)])
    assert float(np.sqrt(np.mean(err ** 2))) < 3.0


def test_one_wrong_landmark_per_photo(truth, camera, fits_true_hand):
    rng = np.random.default_rng(11)
    moved = rng.integers(0, 21, len(truth["photos"]))
    fits = F.fit_many(_inputs(truth, moved=moved), truth["hand"], camera)
    err = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(fits)])
    assert float(np.sqrt(np.mean(err ** 2))) < 4.0
    for k, f in enumerate(fits):
        # the moved point is recognised: biggest residual, down-weighted
        assert int(np.argmax(f.residuals_px)) == moved[k]
        assert f.weights[moved[k]] < 0.1


def test_rounds_resume_the_loop_exactly(truth, camera, monkeypatch):
    # A stage runs in rounds (photo_fit.ROUND_STEPS), the rows still going gathered into a
    # smaller batch: they resume where they stopped (iterate and damping), so the fits equal
    # one uninterrupted loop of max_steps. Wrong landmarks and no neck make the fits long.
    from vpcalib.measure import photo_fit

    rng = np.random.default_rng(5)
    inputs = _inputs(truth, neck=False, moved=rng.integers(0, 21, len(truth["photos"])))
    rounds = F.fit_many(inputs, truth["hand"], camera, recheck=False)
    assert max(int(f.n_steps) for f in rounds) > 2 * photo_fit.ROUND_STEPS[0]   # later rounds ran
    monkeypatch.setattr(photo_fit, "ROUND_STEPS", ())
    whole = F.fit_many(inputs, truth["hand"], camera, recheck=False)
    for a, b in zip(rounds, whole):
        np.testing.assert_allclose(a.y, b.y, rtol=0, atol=1e-8)
        np.testing.assert_allclose(a.cost, b.cost, rtol=1e-10)
        assert bool(a.converged) == bool(b.converged)


def test_missing_landmarks_are_not_used(truth, camera):
    inputs = _inputs(truth)
    drop = [8, 12, 19]
    for p in inputs:
        p.weight[drop] = 0.0
        p.observed_px[drop] = np.nan
    fits = F.fit_many(inputs, truth["hand"], camera)
    for k, f in enumerate(fits):
        assert np.all(f.residuals_px[drop] == 0.0) and np.all(f.weights[drop] == 0.0)
        assert np.all(np.isfinite(f.a)) and np.isfinite(f.reproj_rms_px)
    err = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(fits)])
    # The DOFs that still show in the image stay accurate.
    assert float(np.sqrt(np.mean(err[:, 0, :] ** 2))) < 4.0


def test_no_neck_fit_in_camera_frame(truth, camera):
    fits = F.fit_many(_inputs(truth, neck=False), truth["hand"], camera)
    err = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(fits)])
    assert float(np.sqrt(np.mean(err ** 2))) < 3.0
    for k, f in enumerate(fits):
        p = truth["photos"][k]
        wrist_cam = p["r"] @ truth["palm"][k][:3] + p["t"]
        assert np.linalg.norm(f.palm[:3] - wrist_cam) < 10.0          # camera-frame palm
        assert np.allclose(f.landmarks_cam_mm, f.landmarks_mm)


def test_too_few_landmarks_reported(truth, camera):
    p = _inputs(truth)[0]
    w = np.zeros(21)
    w[[0, 5, 9]] = 1.0
    out = F.fit_many([F.PhotoInput(p.observed_px, w, p.r_nc, p.t_nc_mm, p.press)], truth["hand"], camera)
    assert isinstance(out[0], str) and "3 hand landmarks" in out[0]
    out = F.fit_many([F.PhotoInput(p.observed_px, np.zeros(21), p.r_nc, p.t_nc_mm, p.press)],
                     truth["hand"], camera)
    assert "no hand" in out[0]


def test_two_views_fitted_jointly(truth, camera):
    # Each photo seen by a second camera: view 0 loses the thumb (behind the neck),
    # view 1 the fingertips; one joint fit recovers all 20 DOFs, view 0 alone not.
    import cv2

    rng = np.random.default_rng(8)
    hide0, hide1 = [1, 2, 3, 4], [8, 12, 16, 20]
    joint, alone = [], []
    for p, a_true, palm in zip(truth["photos"], truth["a"], truth["palm"]):
        centre = p["r"].T @ (np.array([0.0, 0.0, 0.0]) - p["t"])                   # camera 0 centre, neck frame
        target = centre + p["r"][2] * 400.0
        r1, t1 = _lookat(target + np.array([250.0, -150.0, -250.0]) + rng.normal(0, 20, 3), target)
        fk = np.asarray(forward_kinematics(jnp.asarray(a_true), jnp.asarray(palm), truth["hand"]))
        px1, _ = cv2.projectPoints(fk, cv2.Rodrigues(r1)[0], t1, K, DIST)
        xy = np.stack([p["noisy"], px1.reshape(21, 2) + rng.normal(0, NOISE_PX, (21, 2))])
        w = np.ones((2, 21))
        w[0, hide0] = 0.0
        w[1, hide1] = 0.0
        joint.append(F.PhotoInput(xy, w, np.stack([p["r"], r1]), np.stack([p["t"], t1])))
        alone.append(F.PhotoInput(xy[0], w[0], p["r"], p["t"]))
    fj = F.fit_many(joint, truth["hand"], camera)
    fa = F.fit_many(alone, truth["hand"], camera)
    ej = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(fj)])
    ea = np.stack([_angle_err_deg(f.a, truth["a"][k], truth["hand"]) for k, f in enumerate(fa)])
    def rms(e):
        return float(np.sqrt(np.mean(e ** 2)))

    print(f"two views: all-DOF RMS {rms(ej):.2f} deg (thumb {rms(ej[:, 0]):.2f}); view 0 alone {rms(ea):.2f} "
          f"(thumb {rms(ea[:, 0]):.2f})")
    assert rms(ej) < 3.0, rms(ej)
    assert rms(ea[:, 0]) > 3 * max(rms(ej[:, 0]), 1.0), (rms(ea[:, 0]), rms(ej[:, 0]))
    for f in fj:
        assert f.residuals_px.shape == (2, 21) and np.all(f.residuals_px[0, hide0] == 0)
        assert f.reproj_rms_px < 2.0 * NOISE_PX
        assert np.all(np.isfinite(f.a_cov))
