"""Detector landmarks' noise grows with the hand's size in pixels (issue 17: photos of any size).

Without ``--sigma-px``, ``vpcalib measure`` gives each photo's detector landmarks a noise of
``DETECTOR_SIGMA_FRAC`` of the hand's box diagonal (``folder.noise_scale``). The fit is then the
same for the same photo at another resolution (px and K scaled alike); with one fixed noise in
px it is not: the robust loss drops points at one size that it keeps at the other."""
import numpy as np

from vpcalib.core._jax import jnp
from vpcalib.core.hand import forward_kinematics, hand_from_length
from vpcalib.measure import FitOptions, PhotoInput, fit_many
from vpcalib.measure.folder import DETECTOR_SIGMA_FRAC, noise_scale
from vpcalib.photos.camera_model import CameraModel
from vpcalib.photos.landmarks import Landmarks2D


def _photos(n=4, seed=3):
    """Synthetic hands in front of a pinhole camera, 2D points with detector-like noise (4.6 %
    of the box diagonal as a mean error, a few points far off, as a detector's are)."""
    rng = np.random.default_rng(seed)
    hand = hand_from_length()
    k = np.array([[900.0, 0.0, 319.5], [0.0, 900.0, 239.5], [0.0, 0.0, 1.0]])
    out = []
    for _ in range(n):
        a = rng.uniform(0.15, 0.6, (5, 4))
        palm = np.array([rng.normal(0, 20), rng.normal(0, 20), rng.uniform(400, 550), *rng.normal(0, 0.3, 3)])
        lm = np.asarray(forward_kinematics(jnp.asarray(a), jnp.asarray(palm), hand))
        px = lm[:, :2] / lm[:, 2:] * k[0, 0] + k[:2, 2]
        diag = float(np.linalg.norm(np.ptp(px, axis=0)))
        px = px + rng.normal(0, 0.046 * diag / np.sqrt(np.pi / 2), px.shape)
        px[rng.choice(21, 2, replace=False)] += rng.normal(0, 0.3 * diag, (2, 2))
        out.append(px)
    return hand, k, out


def _fit(hand, k, pxs, scale, sigma_px):
    ks = k.copy()
    ks[:2] *= scale
    ks[:2, 2] = (k[:2, 2] + 0.5) * scale - 0.5             # OpenCV pixel centres, as the points
    cam = CameraModel.from_arrays(ks)
    inputs = []
    for px in pxs:
        xy = (px + 0.5) * scale - 0.5                      # the same photo, resized
        lm = Landmarks2D(xy, np.ones(21), np.ones(21), "detector:mediapipe")
        inputs.append(PhotoInput(xy, np.ones(21), noise_scale=noise_scale([lm], sigma_px)))
    sigma = 1.0 if sigma_px is None else sigma_px
    opts = FitOptions(sigma_px=sigma, robust_scale_px=2.5 * sigma, warmup_scale_px=8.0 * sigma)
    return np.array([np.asarray(f.a) for f in fit_many(inputs, hand, cam, opts)]), inputs


def test_detector_noise_follows_the_hand_size_so_the_fit_does_not_depend_on_resolution():
    hand, k, pxs = _photos()
    a1, in1 = _fit(hand, k, pxs, 1.0, None)
    a4, in4 = _fit(hand, k, pxs, 4.0, None)
    # the noise is the fraction of each photo's hand, in px
    diag = np.linalg.norm(np.ptp(in1[0].observed_px, axis=0))
    assert np.isclose(in1[0].noise_scale, DETECTOR_SIGMA_FRAC * diag)
    assert np.isclose(in4[0].noise_scale, 4 * in1[0].noise_scale)
    assert np.max(np.abs(a4 - a1)) < 1e-4                  # the same fit at 4x the resolution
    # one fixed noise in px for both sizes: the fits differ
    f1, _ = _fit(hand, k, pxs, 1.0, 4.0)
    f4, _ = _fit(hand, k, pxs, 4.0, 4.0)
    assert np.max(np.abs(f4 - f1)) > 0.02


def test_given_sigma_and_other_sources_keep_one_noise():
    xy = np.random.default_rng(0).uniform(0, 300, (21, 2))
    det = Landmarks2D(xy, np.ones(21), np.ones(21), "detector:mediapipe")
    ann = Landmarks2D(xy, np.ones(21), np.ones(21), "annotations.json")
    assert noise_scale([det], 4.0) == 1.0 and noise_scale([ann], None) == 1.0
    assert noise_scale([det], None) > 1.0
    tiny = Landmarks2D(xy / 30, np.ones(21), np.ones(21), "detector:mediapipe")        # a 10 px hand
    flat = Landmarks2D(np.ones((21, 2)), np.ones(21), np.ones(21), "detector:mediapipe")  # no size
    assert noise_scale([tiny], None) == 1.0 and noise_scale([flat], None) == 1.0        # at least 1 px
