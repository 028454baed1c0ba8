"""Synthetic measurements: a player's true chord minima with measurement noise."""
from __future__ import annotations

import numpy as np

from vpcalib.calibration.evaluate import predict
from vpcalib.core.chords import analyse, stack_targets
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.solve import POLISHED, LevenbergMarquardt


def synthetic_measurements(player, positions, noise_deg: float = 1.5, seed: int = 0, *,
                           cov_deg: float | None = None, palm_noise_mm: float | None = None,
                           palm_noise_rad: float | None = None, neck: NeckGeometry | None = None,
                           chords_source: str = "builtin",
                           solver: LevenbergMarquardt | None = None) -> dict:
    """A measurements document of a synthetic player (true minima + Gaussian noise).

    Parameters
    ----------
    player : vpcalib.core.player.Player
        Ground truth: hand and θ.
    positions : list of ChordPosition
        One photo per position (repeat a position for several photos).
    noise_deg : float
        Standard deviation of the angle noise per DOF, degrees (0: noise-free).
    seed : int
    cov_deg : float, optional
        The per-DOF standard deviation written into ``a_cov`` (degrees);
        default ``noise_deg``, or 1.5 when noise_deg is 0.
    palm_noise_mm, palm_noise_rad : float, optional
        Palm pose noise (position, rotation vector); default 2 mm and 0.02 rad,
        or 0 when ``noise_deg`` is 0. palm_cov always says 2 mm / 0.02 rad (or
        the noise given, if larger).

    Returns
    -------
    dict in the measurements format; each photo's ``diagnostics.synthetic_truth``
    holds the true a and palm. Measured angles are clipped to [0, 1] (the
    measurement stage fits within the range of motion).
    """
    neck = neck or NeckGeometry()
    solver = solver or POLISHED
    rng = np.random.default_rng(seed)
    ans = [analyse(p, neck) for p in positions]
    bad = [a for a in ans if a.status != "ok"]
    if bad:
        raise ValueError(f"position {bad[0].position.id} is invalid: {bad[0].message}")
    sol = predict(player.params, stack_targets([a.targets for a in ans]), player.hand, solver)
    rng_deg = np.degrees(np.asarray(player.hand.rom_rad[..., 1] - player.hand.rom_rad[..., 0])).ravel()
    cov_deg = (noise_deg if noise_deg > 0 else 1.5) if cov_deg is None else cov_deg
    sd_a = noise_deg / rng_deg
    cov_a = np.diag((cov_deg / rng_deg) ** 2)
    quiet = noise_deg == 0
    palm_noise_mm = (0.0 if quiet else 2.0) if palm_noise_mm is None else palm_noise_mm
    palm_noise_rad = (0.0 if quiet else 0.02) if palm_noise_rad is None else palm_noise_rad
    sd_p = np.array([palm_noise_mm] * 3 + [palm_noise_rad] * 3)
    cov_p = np.diag(np.maximum(sd_p, [2.0] * 3 + [0.02] * 3) ** 2)
    photos = []
    for k, an in enumerate(ans):
        a_true = np.asarray(sol.a[k]).ravel()
        p_true = np.asarray(sol.palm[k])
        a_m = np.clip(a_true + sd_a * rng.standard_normal(20), 0.0, 1.0)
        p_m = p_true + sd_p * rng.standard_normal(6)
        photos.append({"image": f"synthetic_{k:03d}_{an.position.id}.png", "chord": an.position.id,
                       "status": "ok", "a": a_m.reshape(5, 4).tolist(), "a_cov": cov_a.tolist(),
                       "palm": p_m.tolist(), "palm_cov": cov_p.tolist(), "neck_known": True,
                       "diagnostics": {"synthetic_truth": {"a": a_true.reshape(5, 4).tolist(),
                                                           "palm": p_true.tolist()}}})
    return {"format": "vpcalib.measurements", "version": 1, "chords_source": chords_source,
            "hand": player.hand.to_json(), "neck": neck.to_json(), "photos": photos}
