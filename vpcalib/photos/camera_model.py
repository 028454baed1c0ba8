"""The camera model's JAX form: OpenCV pinhole + distortion as a pytree, for the fit.

:class:`CameraModel` holds the same intrinsics as
:class:`vpcalib.photos.camera.Camera` (``CameraModel.from_camera``) as arrays,
so a jitted fit takes it as data (a new camera does not recompile) and
differentiates :func:`project_px` through it. Pixel coordinates are OpenCV
(x right, y down, origin at the centre of the top-left pixel).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.photos.camera import Camera


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CameraModel:
    """OpenCV pinhole intrinsics as arrays (a pytree).

    Attributes
    ----------
    k_matrix : (3, 3) array  camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], px
    dist : (8,) array        (k1, k2, p1, p2, k3, k4, k5, k6), OpenCV order; zeros pad
    """

    k_matrix: jax.Array
    dist: jax.Array

    @classmethod
    def from_arrays(cls, k_matrix, dist=None) -> "CameraModel":
        """From a (3, 3) camera matrix and 0..8 OpenCV distortion coefficients.

        Raises ValueError for more than 8 coefficients (thin-prism and tilt
        models are not supported) or a malformed matrix.
        """
        k = np.asarray(k_matrix, dtype=float)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"camera matrix must be a finite (3, 3) with fx, fy > 0, got {k.tolist()}")
        d = np.zeros(8)
        if dist is not None:
            dd = np.ravel(np.asarray(dist, dtype=float))
            if dd.size > 8 and np.any(dd[8:] != 0):
                raise ValueError(f"{dd.size} distortion coefficients: only OpenCV's first 8 "
                                 "(k1 k2 p1 p2 k3 k4 k5 k6) are supported")
            d[:min(dd.size, 8)] = dd[:8]
        return cls(k_matrix=jnp.asarray(k), dist=jnp.asarray(d))

    @classmethod
    def from_camera(cls, camera: Camera) -> "CameraModel":
        """The JAX form of a :class:`vpcalib.photos.camera.Camera`."""
        return cls.from_arrays(camera.K, camera.dist)


def project_px(points_cam_mm: jax.Array, camera: CameraModel) -> jax.Array:
    """Project camera-frame points through the OpenCV pinhole + distortion model.

    Parameters
    ----------
    points_cam_mm : (..., 3) array
        Points in the camera frame (x right, y down, z forward), mm.
    camera : CameraModel

    Returns
    -------
    (..., 2) array
        OpenCV (x, y) pixel coordinates. Points at or behind the camera are
        clamped to z = 1e-3 mm (they then land far off and count little).

    Notes
    -----
    Same formula as ``cv2.projectPoints`` with the rational model (k4..k6
    zero gives the 5-coefficient model); kept here in JAX so the fit can be
    differentiated and batched.
    """
    z = jnp.maximum(points_cam_mm[..., 2], 1e-3)
    x = points_cam_mm[..., 0] / z
    y = points_cam_mm[..., 1] / z
    k1, k2, p1, p2, k3, k4, k5, k6 = [camera.dist[i] for i in range(8)]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    k = camera.k_matrix
    u = k[0, 0] * xd + k[0, 1] * yd + k[0, 2]
    v = k[1, 1] * yd + k[1, 2]
    return jnp.stack([u, v], axis=-1)
