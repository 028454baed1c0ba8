"""Energy parameters: one frozen pytree with named fields, and presets.

The parameters of the paper's energy (eq. 1-3) plus vpcalib's palm-placement
prior. Shapes follow the joint layout of :mod:`vpcalib.core.hand` (finger x DOF).

Which entries of alpha and beta are used is fixed by the model
(:data:`ALPHA_MASK`, :data:`BETA_MASK`); values outside the masks are ignored.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace

import numpy as np

from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.errors import InputError
from vpcalib.core.hand import ROM_DEG
from vpcalib.core.io import read_json

#: alpha_ij couples a_ij to a_i,j-1 along a finger: flexion joints j = 2, 3.
ALPHA_MASK = np.zeros((5, 4))
ALPHA_MASK[:, 2:] = 1.0
#: beta_ij couples a_ij to a_i-1,j of the neighbouring finger: rows 1..4
#: (row 1 couples index to thumb), all DOFs.
BETA_MASK = np.zeros((5, 4))
BETA_MASK[1:, :] = 1.0

PALM_NAMES = ("x_mm", "y_mm", "z_mm", "rx_rad", "ry_rad", "rz_rad")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EnergyParams:
    """Parameters of E = E_f + E_p + E_barre + E_palm.

    Attributes
    ----------
    a0 : (5, 4) array
        Relaxed normalised angles a⁰ (muscles at rest), in [0, 1].
    alpha : (5, 4) array
        Coupling along a finger, alpha_ij (a_ij - a_i,j-1)^2; used where
        :data:`ALPHA_MASK` is 1. Dimensionless.
    beta : (5, 4) array
        Coupling between neighbouring fingers, beta_ij (a_ij - a_i-1,j)^2;
        used where :data:`BETA_MASK` is 1. Dimensionless.
    gamma : (5, 4) array
        Pull to a⁰, gamma_ij (a_ij - a⁰_ij)^2. Dimensionless.
    eta : (5,) array
        Fingertip weight eta_i |p_i - P_i|^2 for a pressing finger, per mm^2;
        also the weight of a barring finger's segment-to-fret-line term.
    palm_kappa : (6,) array
        Palm-placement prior weights: 3 per mm^2 (x, y, z of the wrist) then 3
        per rad^2 (rotation vector).
    palm_offset : (6,) array
        Prior mean of the palm pose relative to the chord: wrist x relative
        to the chord's anchor (mm), wrist y, z (mm), rotation vector (rad).
    """

    a0: jax.Array
    alpha: jax.Array
    beta: jax.Array
    gamma: jax.Array
    eta: jax.Array
    palm_kappa: jax.Array
    palm_offset: jax.Array

    def to_json(self) -> dict:
        return {f.name: np.asarray(getattr(self, f.name)).tolist() for f in fields(self)}

    @classmethod
    def from_json(cls, d: dict, *, path: str = "<params>", where: str = "$") -> "EnergyParams":
        """Build from a dict; every field required, with its shape checked."""
        out = {}
        for f in fields(cls):
            if f.name not in d:
                raise InputError(f"missing weight {f.name!r}", path=path, field=f"{where}.{f.name}",
                                 fix=f"give all of {', '.join(x.name for x in fields(cls))}")
            if not _all_numbers(d[f.name]):
                raise InputError(f"{f.name} must hold numbers only", path=path, field=f"{where}.{f.name}",
                                 fix="write numbers, not strings or true/false (data_schema/params.schema.json)")
            arr = np.asarray(d[f.name], dtype=float)
            want = SHAPES[f.name]
            if arr.shape != want:
                raise InputError(f"{f.name} has shape {arr.shape}, expected {want}", path=path,
                                 field=f"{where}.{f.name}", fix="see data_schema/params.schema.json")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{f.name} has a non-finite value", path=path, field=f"{where}.{f.name}")
            if f.name not in ("palm_offset", "a0") and np.any(arr < 0):
                raise InputError(f"{f.name} has a negative weight", path=path, field=f"{where}.{f.name}",
                                 fix="weights must be >= 0")
            out[f.name] = jnp.asarray(arr)
        return cls(**out)

    def replace(self, **kw) -> "EnergyParams":
        return replace(self, **{k: jnp.asarray(v, dtype=float) for k, v in kw.items()})


def _all_numbers(v) -> bool:
    # np.asarray(..., dtype=float) would read the string "0.5" (and True) as a number
    if isinstance(v, (list, tuple)):
        return all(_all_numbers(x) for x in v)
    return isinstance(v, (int, float)) and not isinstance(v, bool)


SHAPES = {"a0": (5, 4), "alpha": (5, 4), "beta": (5, 4), "gamma": (5, 4), "eta": (5,),
          "palm_kappa": (6,), "palm_offset": (6,)}


def _norm(deg_by_dof) -> np.ndarray:
    """Normalised a for angles (degrees) given per finger and DOF."""
    deg = np.asarray(deg_by_dof, dtype=float)
    lo, hi = ROM_DEG[..., 0], ROM_DEG[..., 1]
    return (deg - lo) / (hi - lo)


#: Relaxed hand (degrees): fingers slightly flexed, cascade from index to
#: little as in the resting posture of the hand; thumb mildly abducted.
RELAXED_DEG = np.array([
    [35.0, 15.0, 15.0, 15.0],   # thumb: CMC abd, CMC flex, MCP, IP
    [0.0, 35.0, 45.0, 20.0],    # index: abd, MCP, PIP, DIP
    [0.0, 38.0, 48.0, 22.0],
    [0.0, 41.0, 50.0, 24.0],
    [0.0, 44.0, 52.0, 26.0],
])


def paper() -> EnergyParams:
    """The seed paper's §4 preset, with vpcalib's choices where it is silent.

    From the paper: alpha_ij = 10, beta_ij = 10, gamma_i1 = 100,
    gamma_i2 = gamma_i3 = 1, eta_i = 10 on pressing fingers (fingertip lengths
    in mm). vpcalib's choices: a⁰ = :data:`RELAXED_DEG`; the abduction DOF
    (column 0, not in the paper) has gamma = 100 like the MCP it sits on and
    no beta coupling; the thumb is not beta-coupled to the index (its joints
    are not the index's); palm prior 0.05 /mm^2 on position and 20 /rad^2 on
    rotation, the wrist centred 20 mm towards the body from the chord's mean
    fingertip target, 95 mm across (beyond the treble edge) and 90 mm behind
    the strings, with the palm at :data:`vpcalib.core.hand.R_NOMINAL` (both the
    mean placement of the built-in library's minima).
    """
    beta = np.zeros((5, 4))
    beta[2:, 1:] = 10.0
    gamma = np.tile([100.0, 100.0, 1.0, 1.0], (5, 1))
    return EnergyParams(
        a0=host_array(_norm(RELAXED_DEG)),
        alpha=host_array(10.0 * ALPHA_MASK),
        beta=host_array(beta),
        gamma=host_array(gamma),
        eta=host_array(np.full(5, 10.0)),
        palm_kappa=host_array([0.05, 0.05, 0.05, 20.0, 20.0, 20.0]),
        palm_offset=host_array(PALM_OFFSET_DEFAULT),
    )


#: Default palm prior mean (see :func:`paper`).
PALM_OFFSET_DEFAULT = np.array([20.0, 95.0, -90.0, 0.0, 0.0, 0.0])

PRESETS = {"paper": paper}


def load_params(source: str | os.PathLike = "paper") -> EnergyParams:
    """A preset name (``"paper"``) or a JSON file holding the parameters.

    The file is either a params file (``data_schema/params.schema.json``) or
    any vpcalib file with a ``"params"`` object (e.g. a calibration result).
    """
    if str(source) in PRESETS:
        return PRESETS[str(source)]()

    return params_from_doc(read_json(source, None), str(source))


def params_from_doc(doc, path: str) -> EnergyParams:
    """The parameters in an already-read JSON document (see :func:`load_params`)."""
    if not isinstance(doc, dict):
        raise InputError("expected a JSON object", path=path, field="$")
    if "params" in doc:
        return EnergyParams.from_json(doc["params"], path=path, where="$.params")
    return EnergyParams.from_json(doc, path=path)
