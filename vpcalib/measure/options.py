"""Hyperparameters of the per-photo reprojection fit (:class:`FitOptions`).

:func:`vpcalib.measure.photo_fit.fit_many` passes the noise and robust scales
to the compiled fit as data (:class:`vpcalib.measure.inputs.PhotoObs`
``noise_px``, ``robust_px``) and the rest of the options as static: a new
``sigma_px`` does not recompile the per-photo fit.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FitOptions:
    """Hyperparameters of the reprojection fit (hashable, static under jit).

    Attributes
    ----------
    sigma_px : float
        Assumed landmark noise (px, 1 sigma): the unit of the residuals and
        the floor of the reported uncertainty.
    loss : str
        ``"geman_mcclure"`` (default: rho = c^2 s / (c^2 + s), bounded, so a
        wrong landmark is dropped rather than bent towards) or ``"cauchy"``.
    robust_scale_px : float
        Scale c (px) of the loss: a landmark off by much more than this
        counts little.
    warmup_scale_px : float
        Each photo is first fitted with a Cauchy loss of this scale (convex
        enough to pull in from the PnP start), then with ``loss``.
    prior_sigma : float
        Weak Gaussian prior on each normalised angle around 0.5 (normalised
        units); it only matters for DOFs the photo does not show. Each photo
        scales it by its ``PhotoInput.prior_scale`` (data): ``vpcalib measure``
        uses 0.6 for detector landmarks (``measure.folder.DETECTOR_PRIOR_SIGMA``),
        this 1.0 for markers and annotations: with 0.6 one of the demo's
        two-view marker shots (Dm7, its thumb tip hidden) fits its thumb
        0.13-0.17 off and drops its seen thumb IP (docs/measure.md, "The angle
        prior").
    coupling_sigma : float
        Sigma of the soft coupling of each finger's distal flexion to the one
        before it (a_i3 - a_i2, normalised): anatomically DIP follows PIP
        (thumb IP follows MCP). Negligible when the fingertip is seen (a
        tip pins a_i3 to ~0.02); it keeps a_i3 sensible when the tip is
        hidden or rejected, and the covariance then says so.
    contact_sigma_mm : float
        How closely a pressing fingertip lies on the string plane (mm), used
        by :func:`fit_hand` to fix the scale of the hand.
    finger_factor_sigma : float
        Prior sigma of log per-finger length factors in :func:`fit_hand`.
    model_error_frac : float
        Optional floor of each photo's robust scale, as a fraction of the
        landmarks' box diagonal (default 0: the final stage's scale adapts to
        the residuals instead, see ``photo_fit.ADAPTIVE_SCALE``).
    max_steps : int
        LM iteration cap per photo and stage (warm-up, final); a vmapped
        batch runs until its slowest start stops, so a poor start is cut
        off here rather than holding up the batch.
    max_steps_hand : int
        LM iteration cap of the joint hand fit.
    rtol, gtol, lambda_init : float
        Stopping tests and initial damping, as in :class:`vpcalib.core.solve.LevenbergMarquardt`.
        ``rtol`` is 1e-6 (it was 1e-9; the energy solve's is 1e-10): a real hand's residuals are large, so
        Gauss-Newton converges linearly, and 1e-9 took tens of steps that moved no angle by
        more than 0.007 normalised units (docs/measure.md, "the fit in rounds").
    """

    sigma_px: float = 1.0
    loss: str = "geman_mcclure"
    robust_scale_px: float = 2.5
    warmup_scale_px: float = 8.0
    prior_sigma: float = 1.0
    coupling_sigma: float = 0.25
    contact_sigma_mm: float = 1.5
    finger_factor_sigma: float = 0.1
    model_error_frac: float = 0.0
    max_steps: int = 40
    max_steps_hand: int = 60
    rtol: float = 1e-6
    gtol: float = 1e-8
    lambda_init: float = 1e-3
