"""Each photo's angle prior (issue 17's one-view 3D check): ``PhotoInput.prior_scale`` is data,
and ``vpcalib measure`` tightens it for detector landmarks (``folder.DETECTOR_PRIOR_SIGMA``),
where one view and ~4 % noise leave the fingers' flexion in depth to the prior; markers and
annotations keep ``FitOptions.prior_sigma``."""
import numpy as np
import pytest

from vpcalib.core._jax import jnp
from vpcalib.core.hand import forward_kinematics, hand_from_length
from vpcalib.measure import FitOptions, PhotoInput, fit_many
from vpcalib.measure.folder import DETECTOR_PRIOR_SIGMA, prior_scale
from vpcalib.measure.residuals import prior_residuals
from vpcalib.photos.camera_model import CameraModel
from vpcalib.photos.landmarks import Landmarks2D


def test_detector_landmarks_get_the_tighter_prior_others_the_default():
    xy = np.random.default_rng(0).uniform(0, 300, (21, 2))
    det = Landmarks2D(xy, np.ones(21), np.ones(21), "detector:mediapipe")
    ann = Landmarks2D(xy, np.ones(21), np.ones(21), "annotations.json")
    assert prior_scale([ann]) == 1.0 and prior_scale([ann, ann]) == 1.0
    assert np.isclose(prior_scale([det]) * FitOptions().prior_sigma, DETECTOR_PRIOR_SIGMA)
    assert prior_scale([ann, det]) == prior_scale([det])        # a shot with any detector view
    with pytest.raises(ValueError, match="prior_scale"):
        PhotoInput(xy, np.ones(21), prior_scale=0.0)


def test_prior_scale_weighs_the_prior_and_pulls_the_angles():
    """The prior residuals scale by 1 / prior_scale; with one view and detector-like noise, a
    tighter prior holds the fitted angles nearer 0.5 (the DOFs the noise leaves loose), the same
    points and options otherwise."""
    y = np.full(26, 0.2)
    obs = PhotoInput(np.zeros((21, 2)), np.ones(21), prior_scale=0.5).obs()
    r1 = np.asarray(prior_residuals(jnp.asarray(y), FitOptions()))
    r2 = np.asarray(prior_residuals(jnp.asarray(y), FitOptions(), obs))
    np.testing.assert_allclose(r2[:20], 2.0 * r1[:20])
    np.testing.assert_allclose(r2[20:], r1[20:])                # the coupling terms are not the prior

    rng = np.random.default_rng(4)
    hand = hand_from_length()
    k = np.array([[900.0, 0.0, 319.5], [0.0, 900.0, 239.5], [0.0, 0.0, 1.0]])
    loose, tight = [], []
    for _ in range(4):
        a = rng.uniform(0.15, 0.6, (5, 4))
        palm = np.array([rng.normal(0, 20), rng.normal(0, 20), rng.uniform(400, 550), *rng.normal(0, 0.3, 3)])
        lm = np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), hand))
        px = lm[:, :2] / lm[:, 2:] * k[0, 0] + k[:2, 2]
        s = 0.04 * float(np.linalg.norm(np.ptp(px, axis=0))) / np.sqrt(np.pi / 2)
        px = px + rng.normal(0, s, px.shape)
        loose.append(PhotoInput(px, np.ones(21)))
        tight.append(PhotoInput(px, np.ones(21), prior_scale=0.4))
    opts = FitOptions(sigma_px=s, robust_scale_px=2.5 * s, warmup_scale_px=8.0 * s)
    fits = fit_many(loose + tight, hand, CameraModel.from_arrays(k), opts)
    off = np.array([np.mean(np.abs(np.asarray(f.a) - 0.5)) for f in fits])
    assert np.all(off[4:] < off[:4])
