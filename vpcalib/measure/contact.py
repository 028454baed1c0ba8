"""Pads on the string plane: the contact term of the per-photo fit (issue 18).

A monocular fit with a default hand size and an unknown focal length does not pin the
hand's depth: the reprojection cost hardly changes when a finger tilts towards or away
from the camera, and the fitted pads of real photos lie tens of mm off the registered
string plane. A pressing fingertip TOUCHES that plane, and the neck registration gives
the plane in the fit's own (neck) frame (z = ``board_z_mm``, the string side at +z). The
contact term adds one residual row per finger index..little::

    h_i = z(pad_i) - board_z_mm          (pad: back_mm from the tip towards the DIP, mm)
    r_i = sqrt(press_i) * q(h_i / sd_mm)

with the Cauchy residual ``q(r) = sign(r) c sqrt(log(1 + r^2 / c^2))``, so that ``r_i^2``
is the Cauchy cost ``c^2 log(1 + r^2/c^2)``, on both sides of the plane (a finger that
does not press may lie below the string plane beside the fingerboard). Which fingers press is unknown
before the chord is decoded: every finger whose tip was seen gets ``press_i = 1``
(:attr:`vpcalib.measure.inputs.PhotoObs.press`), and the Cauchy tail lets a lifted
finger float (its pull falls as ``1 / h``), while a pressing finger lying a few mm off
the plane is pulled onto it. One pass, not fit-decode-refit: the decode itself needs the
press points this term corrects, and the robust term costs no second compiled fit.

The residuals are appended to the fit's IRLS residual vector
(:func:`vpcalib.measure.photo_fit.fit_photos`, ``contact_pads``), so the fit stays one
batched Levenberg-Marquardt call.
"""
from __future__ import annotations

from dataclasses import dataclass

from vpcalib.core._jax import jax, jnp
from vpcalib.core.energy import unpack
from vpcalib.core.hand import HandGeometry, forward_kinematics
from vpcalib.measure.inputs import PhotoObs
from vpcalib.measure.press import PAD_BACK_MM

#: 21-point indices of the tips and DIPs of index..little.
TIP_IDX = (8, 12, 16, 20)
DIP_IDX = (7, 11, 15, 19)


@dataclass(frozen=True)
class PadContact:
    """Settings of the contact term (hashable: static under jit).

    Attributes
    ----------
    sd_mm : float
        How closely a pressing pad lies on the string plane, mm (1 sigma): 2 mm chosen among
        1 / 2 / 3 / 5 mm on the even-numbered real photos (docs/neck.md).
    cauchy_scale : float
        Cauchy scale c of the term, in units of ``sd_mm``: a pad ``c * sd_mm`` off
        the plane pulls half as hard as a quadratic term would.
    back_mm : float
        Pad = this far from the fitted tip towards the fitted DIP, mm
        (:data:`vpcalib.measure.press.PAD_BACK_MM`).
    """

    sd_mm: float = 2.0
    cauchy_scale: float = 2.0
    back_mm: float = PAD_BACK_MM


def pad_heights_mm(y: jax.Array, hand: HandGeometry, obs: PhotoObs, back_mm: float) -> jax.Array:
    """(4,) height of the pads of index..little above the string plane (neck frame z - board_z_mm), mm."""
    a, palm = unpack(y)
    lm = forward_kinematics(a, palm, hand)
    tip, dip = lm[jnp.asarray(TIP_IDX)], lm[jnp.asarray(DIP_IDX)]
    d = dip - tip
    n = jnp.sqrt(jnp.sum(d ** 2, axis=-1, keepdims=True) + 1e-12)
    return (tip + back_mm * d / n)[:, 2] - obs.board_z_mm


def cauchy_residual(r: jax.Array, c: float) -> jax.Array:
    """``sign(r) c sqrt(log(1 + r^2/c^2))``, written ``r sqrt(log1p(u) / u)`` (u = r^2/c^2) so that
    it is smooth at 0 (slope 1) for the Gauss-Newton Jacobian."""
    u = (r / c) ** 2
    big = u > 1e-6
    us = jnp.where(big, u, 1.0)
    return r * jnp.sqrt(jnp.where(big, jnp.log1p(us) / us, 1.0 - 0.5 * u))


def contact_residuals(y: jax.Array, hand: HandGeometry, obs: PhotoObs, contact: PadContact) -> jax.Array:
    """(4,) contact residual rows of index..little (see the module docstring); their squared
    sum is the term's cost. ``obs.press[1:]`` weights the fingers (0: no contact term)."""
    r = pad_heights_mm(y, hand, obs, contact.back_mm) / contact.sd_mm
    return jnp.sqrt(jnp.clip(obs.press[1:], 0.0, None)) * cauchy_residual(r, contact.cauchy_scale)
