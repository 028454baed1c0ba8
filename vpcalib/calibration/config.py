"""Calibration configuration: parameter sharing, prior, reference preset, defaults."""
from __future__ import annotations

import json
import os

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json

#: Sharing choices per field, and the default (what 12+ chords determine).
SHARING_CHOICES = {
    "a0": ("joint", "fixed"),
    "alpha": ("hand", "finger", "dof", "joint", "fixed"),
    "beta": ("hand", "finger", "dof", "joint", "fixed"),
    "gamma": ("hand", "finger", "dof", "joint", "fixed"),
    "eta": ("hand", "finger", "fixed"),
    "palm_kappa": ("hand", "dof", "joint", "fixed"),
    "palm_offset": ("joint", "fixed"),
}


DEFAULT_CONFIG = {
    "format": "vpcalib.calibration_config",
    "version": 1,
    "reference": "paper",
    "sharing": {"a0": "joint", "alpha": "hand", "beta": "hand", "gamma": "dof", "eta": "hand",
                "palm_kappa": "dof", "palm_offset": "joint"},
    "prior": {"scale": 1.0, "a0_sd": 0.25, "log_weight_sd": 1.5, "palm_offset_sd_mm": 30.0,
              "palm_offset_sd_rad": 0.3},
    "use_palm": True,
    "max_iter": 60,
    "tol": 1e-10,
    "holdout": [],
}


def make_config(overrides: dict | None = None) -> dict:
    """DEFAULT_CONFIG updated (one level deep for dicts) with ``overrides``."""
    cfg = json.loads(json.dumps(DEFAULT_CONFIG))
    for k, v in (overrides or {}).items():
        if k not in cfg:
            raise InputError(f"unknown config key {k!r}", field=f"$.{k}",
                             fix=f"use {', '.join(x for x in cfg if x not in ('format', 'version'))}")
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            unknown = set(v) - set(cfg[k])
            if unknown:
                raise InputError(f"unknown key(s) {', '.join(sorted(unknown))}", field=f"$.{k}",
                                 fix=f"use {', '.join(cfg[k])}")
            cfg[k].update(v)
        else:
            cfg[k] = v
    for f, s in cfg["sharing"].items():
        if f not in SHARING_CHOICES:
            raise InputError(f"unknown sharing field {f!r}", field=f"$.sharing.{f}",
                             fix=f"use one of {', '.join(SHARING_CHOICES)}")
        if s not in SHARING_CHOICES[f]:
            raise InputError(f"sharing {s!r} not allowed for {f}", field=f"$.sharing.{f}",
                             fix=f"use one of {', '.join(SHARING_CHOICES[f])}")
    return cfg


def load_config(path: str | os.PathLike | None) -> dict:
    """Read a calibration config file (data_schema/calibration_config.schema.json)."""
    if path is None:
        return make_config()

    doc = read_json(path, "calibration_config")
    try:
        return make_config({k: v for k, v in doc.items() if k not in ("format", "version")})
    except InputError as e:
        raise InputError(e.message, path=str(path), field=e.field, fix=e.fix) from None
