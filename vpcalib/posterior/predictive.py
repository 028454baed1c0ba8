"""Posterior-predictive pose tables: each chord's angles with error bars.

For M posterior draws θ_m and C chord positions, the core minimiser solves
all C x M problems in batched compiled calls
(:func:`vpcalib.core.solve.minimize_batch` with ``params_batched=True``, the
:class:`~vpcalib.core.params.EnergyParams` pytree stacked over draws). The table
is the core's pose table (:func:`vpcalib.core.table.build_table`) at the posterior
median θ, with per position, over the draws:

* ``a_mean``, ``a_std``, ``a_q05``, ``a_q95`` (normalised, 5 x 4);
* ``angles_rad_mean``, ``angles_rad_std``, ``angles_rad_q05``, ``angles_rad_q95``;
* ``draws_converged``: fraction of draws whose inner solve converged;

and at top level ``posterior`` (source, n_draws, calibration, convergence).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpcalib.core._jax import jax, jnp
from vpcalib.core.batch import bucket_size, chunk_starts, pad_array
from vpcalib.core.chords import analyse, stack_targets
from vpcalib.core.hand import angles_rad
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.solve import LevenbergMarquardt, minimize_batch
from vpcalib.core.table import TIP_TOLERANCE_MM, build_table

#: Problems per compiled call, at most; a call is padded to BUCKET_QUANTUM
#: times a power of two (:mod:`vpcalib.core.batch`): few programs for any size.
CHUNK = 256
BUCKET_QUANTUM = 16


@dataclass(frozen=True)
class Predictive:
    """Inner minima over draws for a set of chords.

    Attributes
    ----------
    a : (C, M, 5, 4) ndarray     normalised angles per chord and draw
    palm : (C, M, 6) ndarray
    converged : (C, M) bool
    """

    a: np.ndarray
    palm: np.ndarray
    converged: np.ndarray


@jax.jit
def _unpack_many(theta, layout):
    """EnergyParams pytree with a leading draw axis (M,) from θ draws (M, P)."""
    return jax.vmap(layout.unpack)(theta)


def predict_draws(layout, theta: np.ndarray, targets_list, hand, solver=None) -> Predictive:
    """Solve every chord (list of ChordTargets) at every draw θ (M, P).

    ``layout`` unpacks θ: a :class:`~vpcalib.calibration.layout.ThetaLayout`
    (or a :class:`~vpcalib.calibration.problem.CalibrationProblem`, which
    holds one).

    All C x M solves go through :func:`vpcalib.core.solve.minimize_batch` in
    chunks of :data:`CHUNK` (params batched over the flattened chord x draw
    axis).
    """

    solver = solver or LevenbergMarquardt()
    theta = np.asarray(theta, float)
    M, C = theta.shape[0], len(targets_list)
    params = _unpack_many(jnp.asarray(theta), layout)                  # leading M
    tg = stack_targets(list(targets_list))                               # leading C
    # flattened index k = c * M + m
    c_idx = np.repeat(np.arange(C), M)
    m_idx = np.tile(np.arange(M), C)
    n = C * M
    size = bucket_size(n, BUCKET_QUANTUM, CHUNK)
    out_a, out_palm, out_conv = [], [], []
    for s in chunk_starts(n, size):
        ci, mi = c_idx[s:s + size], m_idx[s:s + size]
        k = len(ci)
        ci, mi = pad_array(ci, size), pad_array(mi, size)
        p = jax.tree_util.tree_map(lambda x: x[mi], params)
        t = jax.tree_util.tree_map(lambda x: x[ci], tg)
        sol = minimize_batch(p, t, hand, solver, params_batched=True)
        out_a.append(np.asarray(sol.a)[:k])
        out_palm.append(np.asarray(sol.palm)[:k])
        out_conv.append(np.asarray(sol.converged)[:k])
    a = np.concatenate(out_a).reshape(C, M, 5, 4)
    palm = np.concatenate(out_palm).reshape(C, M, 6)
    conv = np.concatenate(out_conv).reshape(C, M)
    return Predictive(a=a, palm=palm, converged=conv)


def _stats(x: np.ndarray) -> dict:
    """mean, std, q05, q95 over axis 0 of (M, 5, 4)."""
    q = np.quantile(x, [0.05, 0.95], axis=0)
    return {"mean": x.mean(0), "std": x.std(0, ddof=1) if x.shape[0] > 1 else np.zeros(x.shape[1:]),
            "q05": q[0], "q95": q[1]}


def build_posterior_table(positions, draws, *, neck=None, solver=None, tip_tolerance_mm=None,
                          source: str = "builtin", hand=None, progress=None) -> dict:
    """The posterior-predictive pose table (pose_table schema).

    Parameters
    ----------
    positions : list of ChordPosition
    draws : vpcalib.posterior.run.PosteriorDraws
    neck : NeckGeometry, optional      default: the calibration's measurements' neck
    hand : HandGeometry, optional      default: the calibration's hand
    """

    solver = solver or LevenbergMarquardt()
    calib = draws.calib
    hand = calib.hand if hand is None else hand
    if neck is None:
        neck = NeckGeometry.from_json(calib.neck) if calib.neck else NeckGeometry()
    central = calib.unpack(jnp.asarray(draws.median))
    table = build_table(positions, central, hand, neck, solver,
                        tip_tolerance_mm=tip_tolerance_mm or TIP_TOLERANCE_MM, source=source,
                        params_source=draws.source, progress=progress)
    ans = [analyse(p, neck) for p in positions]
    ok = [k for k, a in enumerate(ans) if a.targets is not None]
    if ok:
        pred = predict_draws(calib.layout, draws.theta, [ans[k].targets for k in ok], hand, solver)
        for j, k in enumerate(ok):
            e = table["positions"][k]
            a = pred.a[j]
            ang = np.asarray(jax.vmap(lambda x: angles_rad(x, hand))(jnp.asarray(a)))
            sa, sg = _stats(a), _stats(ang)
            for key in ("mean", "std", "q05", "q95"):
                e[f"a_{key}"] = np.asarray(sa[key]).round(9).tolist()
                e[f"angles_rad_{key}"] = np.asarray(sg[key]).round(9).tolist()
            e["draws_converged"] = float(np.mean(pred.converged[j]))
    table["posterior"] = {
        "source": draws.source, "n_draws": int(draws.theta.shape[0]),
        "central": "posterior median of each parameter",
        "intervals": "a_q05/a_q95: 5 and 95 % quantiles over the draws (90 % interval)",
        "calibration": {"path": calib.path, "fingerprint": calib.fingerprint},
        "converged": bool(draws.converged), "convergence_message": draws.message,
    }
    return table


def format_posterior_table(table: dict) -> str:
    """The lines a posterior-predictive table adds to its summary: convergence
    and the spread of the joint angles over the draws."""
    post = table["posterior"]
    lines = []
    if not post["converged"]:
        lines.append(f"warning: the posterior did not converge ({post['convergence_message']})")
    sd = [np.degrees(np.max(e["angles_rad_std"])) for e in table["positions"] if "angles_rad_std" in e]
    if sd:
        lines.append(f"posterior predictive over {post['n_draws']} draws: largest joint-angle sd "
                     f"{max(sd):.2f} deg, median over chords {np.median(sd):.2f} deg")
    return "\n".join(lines)
