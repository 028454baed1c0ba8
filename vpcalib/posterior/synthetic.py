"""Synthetic players calibrated for tests and benchmarks; coverage helpers."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import vpcalib.calibration as cal
from vpcalib.core._jax import jnp
from vpcalib.core.chords import load_library, select
from vpcalib.core.player import Player


def interval_coverage(lo, hi, truth) -> np.ndarray:
    """Boolean (…) array: truth inside [lo, hi] (elementwise)."""
    truth = np.asarray(truth)
    return (np.asarray(lo) <= truth) & (truth <= np.asarray(hi))


def chain_length_needed(tau, tau_factor: float = 50.0) -> int:
    """Steps needed for a chain to be ``tau_factor`` τ long (max over parameters)."""
    return int(math.ceil(tau_factor * float(np.nanmax(tau))))


# ------------------------------------------------------- synthetic players

#: A small sharing pattern (3 parameters: log-factors of alpha, beta and the
#: palm prior, one each for the hand) for tests and demonstrations.
SMALL_SHARING = {"a0": "fixed", "alpha": "hand", "beta": "hand", "gamma": "fixed", "eta": "fixed",
                 "palm_kappa": "hand", "palm_offset": "fixed"}


@dataclass(frozen=True)
class SyntheticCalibration:
    """A synthetic player calibrated by :func:`vpcalib.calibration.outer.fit`.

    Attributes
    ----------
    fit : vpcalib.calibration.outer.FitResult      θ̂, Laplace covariance, problem at θ̂
    theta_true : (P,) ndarray              the player's θ in the problem's layout
    measurements : dict                    the synthetic measurements document
    holdout : list of int                  photo indices not fitted
    """

    fit: object
    theta_true: np.ndarray
    measurements: dict
    holdout: list


def synthetic_calibration(player, fit_ids, holdout_ids=(), *, sharing=None, noise_deg: float = 1.5,
                          seed: int = 0, chords="builtin") -> SyntheticCalibration:
    """Measure a synthetic player on chords ``fit_ids`` + ``holdout_ids`` and calibrate.

    The player's parameters are first projected on the problem's layout
    (θ_true = pack(params), params_true = unpack(θ_true)), so the truth lies
    inside the model (sharing and gauge) and coverage can be checked against it.
    Measurements come from the calibration stage's generator
    (:func:`vpcalib.calibration.synthetic.synthetic_measurements`).
    """

    lib = load_library(chords)
    ids = list(fit_ids) + list(holdout_ids)
    pos = select(lib, ids)
    cfg = cal.make_config({"sharing": dict(sharing or SMALL_SHARING)})
    hold = list(range(len(fit_ids), len(ids)))
    # the layout (θ names, selection) comes from a problem of the same chords
    meas0 = cal.synthetic_measurements(player, pos, noise_deg=noise_deg, seed=seed)
    prob0 = cal.build_problem(meas0, cfg, exclude=hold)
    theta_true = np.clip(cal.pack_theta(player.params, prob0), np.asarray(prob0.lower), np.asarray(prob0.upper))
    truth = Player(player.name, player.hand_length_mm, player.hand,
                   prob0.unpack(jnp.asarray(theta_true)))
    meas = cal.synthetic_measurements(truth, pos, noise_deg=noise_deg, seed=seed)
    prob = cal.build_problem(meas, cfg, exclude=hold)
    return SyntheticCalibration(fit=cal.fit(prob), theta_true=theta_true, measurements=meas, holdout=hold)
