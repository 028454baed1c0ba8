"""θ's layout: which entries of the energy parameters each calibration unknown moves.

θ (P,) is relative to a reference parameter set (the config's ``reference``):

* ``a0[finger.dof]`` (kind ``"a0"``): relaxed normalised angles, absolute;
* ``log_<w>[group]`` (kind ``"log_weight"``) for w in alpha, beta, gamma, eta,
  palm_kappa: the log of a factor multiplying the reference weights of that
  group (the sharing choice says which entries form a group); entries that are
  0 in the reference stay 0;
* ``palm_offset[k]`` (kind ``"palm_offset"``): the palm-placement prior mean,
  absolute.

The gauge: the gamma group holding :data:`GAUGE_ENTRY` is never fitted (E's
minimiser does not change when all weights scale together).

:class:`ThetaLayout` is the one place θ is packed and unpacked; the prior,
the log-posterior, predictive tables and parameter recovery read kinds and
groups from it rather than parsing names. It is stored in calibration.json
(``$.theta.layout``) and read back with :meth:`ThetaLayout.from_json`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vpcalib.core._jax import host_array, jax, jnp
from vpcalib.core.hand import DOF_NAMES, FINGER_NAMES
from vpcalib.core.params import ALPHA_MASK, BETA_MASK, PALM_NAMES, EnergyParams

__all__ = ["ThetaLayout", "build_layout", "WEIGHT_FIELDS", "GAUGE_ENTRY", "COL_NAMES", "KINDS",
           "entry_name"]

WEIGHT_FIELDS = ("alpha", "beta", "gamma", "eta", "palm_kappa")
#: (field, index) of the weight whose group is held fixed (the gauge).
GAUGE_ENTRY = ("gamma", (1, 1))
COL_NAMES = ("abd", "j1", "j2", "j3")
#: Kinds of θ entries.
KINDS = ("a0", "log_weight", "palm_offset")
_FIELDS = ("a0",) + WEIGHT_FIELDS + ("palm_offset",)


def entry_name(field_name: str, idx: tuple) -> str:
    """Name of one parameter entry, e.g. ``index.j1`` or ``x_mm``."""
    if field_name in ("palm_kappa", "palm_offset"):
        return PALM_NAMES[idx[0]]
    if field_name == "eta":
        return FINGER_NAMES[idx[0]]
    i, j = idx
    return f"{FINGER_NAMES[i]}.{DOF_NAMES[i][j]}"


def _group_label(field_name: str, idx: tuple, sharing: str) -> str:
    if sharing == "hand":
        return "hand"
    if field_name in ("palm_kappa", "palm_offset"):
        if sharing == "dof":
            return "position" if idx[0] < 3 else "rotation"
        return PALM_NAMES[idx[0]]
    if sharing == "finger":
        return FINGER_NAMES[idx[0]]
    if sharing == "dof":
        return COL_NAMES[idx[1]]
    return entry_name(field_name, idx)


@dataclass(frozen=True)
class _LayoutInfo:
    # Static facts; compare=False so that layouts of equal shapes share compiled code.
    names: tuple = field(compare=False)
    fields: tuple = field(compare=False)


@dataclass(frozen=True)
class ThetaLayout:
    """How θ (P,) maps onto :class:`~vpcalib.core.params.EnergyParams` (a pytree).

    Attributes
    ----------
    ref : EnergyParams
        The reference parameters: the entries θ does not move, and the base of
        the log-factors.
    s : dict of str to (n_entries, P) array
        Selection matrices: entry e of field f is θ[k] where ``s[f][e, k] == 1``
        (at most one 1 per row; a zero row keeps the reference value).
    info : _LayoutInfo
        ``names`` (P,) and, per entry, the parameter field it moves.
    """

    ref: EnergyParams
    s: dict
    info: _LayoutInfo

    @property
    def names(self) -> tuple:
        """Names of θ's P entries, in order."""
        return self.info.names

    @property
    def size(self) -> int:
        return len(self.info.names)

    @property
    def fields(self) -> tuple:
        """(P,) the EnergyParams field each θ entry moves."""
        return self.info.fields

    @property
    def kinds(self) -> tuple:
        """(P,) ``"a0"``, ``"log_weight"`` or ``"palm_offset"`` per entry."""
        return tuple(f if f in ("a0", "palm_offset") else "log_weight" for f in self.info.fields)

    @property
    def log_mask(self) -> np.ndarray:
        """(P,) bool: entries that are log-factors of weights."""
        return np.array([k == "log_weight" for k in self.kinds], bool)

    def rows_of(self, k: int) -> np.ndarray:
        """Flat indices of the entries of field ``fields[k]`` that θ[k] sets."""
        return np.flatnonzero(np.asarray(self.s[self.info.fields[k]])[:, k])

    def unpack(self, theta: jax.Array) -> EnergyParams:
        """θ (P,) -> EnergyParams: fitted entries from θ, the rest from ``ref`` (traceable)."""
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((self, theta))):
            return _unpack(self, theta)
        # eager: one compiled program instead of ~30 small eager ones (one per op and shape)
        return _unpack_jit(self, theta)

    def pack(self, params: EnergyParams) -> np.ndarray:
        """EnergyParams -> θ (P,), by least squares over each group's entries
        (exact when ``params`` follows the sharing pattern and the gauge)."""
        num, den = np.zeros(self.size), np.zeros(self.size)
        for f in _FIELDS:
            sm = np.asarray(self.s[f])
            v = np.ravel(np.asarray(getattr(params, f), dtype=float))
            if f in WEIGHT_FIELDS:
                b = np.ravel(np.asarray(getattr(self.ref, f)))
                ok = (b > 0) & (v > 0)
                v = np.where(ok, np.log(np.where(ok, v, 1.0) / np.where(ok, b, 1.0)), 0.0)
            num += sm.T @ v
            den += sm.sum(axis=0)
        return num / np.maximum(den, 1.0)

    def to_json(self) -> dict:
        """``{"names", "kinds", "fields", "entries", "gauge"}``: per θ entry the
        flat indices of the parameter entries it sets (the reference is stored
        beside it, in the calibration's ``reference`` and ``params``)."""
        return {"names": list(self.names), "kinds": list(self.kinds), "fields": list(self.fields),
                "entries": [self.rows_of(k).tolist() for k in range(self.size)],
                "gauge": {"field": GAUGE_ENTRY[0], "index": list(GAUGE_ENTRY[1])}}

    @classmethod
    def from_json(cls, doc: dict, ref: EnergyParams) -> "ThetaLayout":
        """The layout of :meth:`to_json`, over the reference ``ref``."""
        names, fields, entries = tuple(doc["names"]), tuple(doc["fields"]), doc["entries"]
        if not (len(names) == len(fields) == len(entries)):
            raise ValueError("layout: names, fields and entries differ in length")
        P = len(names)
        s = {}
        for f in _FIELDS:
            n = int(np.asarray(getattr(ref, f)).size)
            m = np.zeros((n, P))
            for k in range(P):
                if fields[k] == f:
                    m[np.asarray(entries[k], int), k] = 1.0
            s[f] = host_array(m)
        return cls(ref, s, _LayoutInfo(names, fields))


jax.tree_util.register_dataclass(ThetaLayout, data_fields=["ref", "s"], meta_fields=["info"])


def _unpack(layout: ThetaLayout, theta) -> EnergyParams:
    theta = jnp.asarray(theta)
    out = {}
    for f in ("a0", "palm_offset"):
        base = jnp.asarray(getattr(layout.ref, f))
        free = jnp.reshape(jnp.sum(layout.s[f], axis=1) > 0, base.shape)
        out[f] = jnp.where(free, jnp.reshape(layout.s[f] @ theta, base.shape), base)
    for f in WEIGHT_FIELDS:
        base = jnp.asarray(getattr(layout.ref, f))
        out[f] = base * jnp.exp(jnp.reshape(layout.s[f] @ theta, base.shape))
    return EnergyParams(**out)


_unpack_jit = jax.jit(_unpack)


def build_layout(ref: EnergyParams, sharing: dict) -> ThetaLayout:
    """The layout of a sharing choice (``config["sharing"]``) over ``ref``."""
    names: list[str] = []
    fields: list[str] = []
    rows: dict[str, list] = {}
    groups: dict[tuple, int] = {}
    gauge_group = None
    if sharing["gamma"] != "fixed":
        gauge_group = ("gamma", _group_label("gamma", GAUGE_ENTRY[1], sharing["gamma"]))
    used = {"alpha": ALPHA_MASK, "beta": BETA_MASK}
    for f in _FIELDS:
        base = np.asarray(getattr(ref, f))
        rows[f] = []
        sh = sharing[f]
        for idx in np.ndindex(base.shape):
            col = None
            # Couplings that are 0 in the reference (or outside the model's
            # masks) stay 0: a log-factor cannot switch them on.
            if f in used:
                structural_zero = base[idx] == 0 or used[f][idx] == 0
            else:
                structural_zero = f in WEIGHT_FIELDS and base[idx] == 0
            if sh != "fixed" and not structural_zero:
                key = (f, _group_label(f, idx, sh))
                if key != gauge_group:
                    if key not in groups:
                        groups[key] = len(names)
                        prefix = f if f in ("a0", "palm_offset") else f"log_{f}"
                        names.append(f"{prefix}[{key[1]}]")
                        fields.append(f)
                    col = groups[key]
            rows[f].append(col)
    P = len(names)
    s = {}
    for f, cols in rows.items():
        m = np.zeros((len(cols), P))
        for r, c in enumerate(cols):
            if c is not None:
                m[r, c] = 1.0
        s[f] = host_array(m)
    return ThetaLayout(ref, s, _LayoutInfo(tuple(names), tuple(fields)))
