"""The study file: players, stages and their settings, checked before anything runs.

A study file (``data_schema/study.schema.json``) lists players, each either a
photo folder (with optional camera, labels / annotations, as ``vpcalib
measure``) or a ready ``measurements.json``, the stages to run for every
player, in pipeline order, and per-stage settings. Relative paths are relative to the study file's
folder. :func:`load_study` checks everything it can without computing: the
schema, unknown stages, the stage chain, missing folders and files, the kind and
schema of the players' vpcalib files (measurements, camera, neck points), duplicate
player names. An error is one :class:`~vpcalib.core.errors.InputError` raised
before any stage starts.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json, validate

#: The stages of a player, in pipeline order.
STAGES = ("measure", "calibrate", "sample", "table")
#: The stage each stage reads the output of.
NEEDS = {"measure": None, "calibrate": "measure", "sample": "calibrate", "table": "calibrate"}

#: Settings of each stage and their defaults (see docs/study.md); literals, so that checking a study
#: file loads no JAX (tests/test_study.py asserts they are the commands' defaults).
DEFAULT_SETTINGS = {
    "measure": {"chords": "builtin", "hand_length_mm": 185.0, "fit_segments": True,
                "detect": True, "sigma_px": None, "landmarks": "auto", "hand": "auto"},
    "calibrate": {"config": {}, "holdout": [], "seed": 0, "max_iter": None},
    "sample": {"steps": 600, "walkers": None, "warmup": 80, "move": "hmc", "seed": 0, "check_every": 100,
               "tau_factor": 50.0, "init_scale": 1.0, "summary_draws": 200},
    "table": {"chords": "builtin", "select": None, "draws": 32, "seed": 0},
}

#: ``vpcalib measure --landmarks`` choices (its LANDMARK_SOURCES, as a literal: see above).
LANDMARK_SOURCES = ("auto", "detector", "markers", "annotations")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


@dataclass(frozen=True)
class PlayerSpec:
    """One player of a study (absolute paths).

    Attributes
    ----------
    name : str                    folder name of the player's outputs
    photos : str or None          photo folder, or None
    camera : str or None          camera.json of the photos; None: as ``vpcalib measure`` without
                                  ``--camera`` (EXIF focal length, else one fitted per photo)
    labels, annotations, neck_file : str or None   optional inputs of ``vpcalib measure``
    measurements : str or None    a ready measurements.json (instead of photos)
    """

    name: str
    photos: str | None = None
    camera: str | None = None
    labels: str | None = None
    annotations: str | None = None
    measurements: str | None = None
    neck_file: str | None = None


@dataclass(frozen=True)
class Study:
    """A checked study file.

    Attributes
    ----------
    path : str                    the study file
    players : tuple of PlayerSpec
    stages : tuple of str         a subset of :data:`STAGES`, in pipeline order
    settings : dict               stage -> settings (defaults filled in)
    retries : int                 Dask retries of a task that raised an unexpected error
    """

    path: str
    players: tuple
    stages: tuple
    settings: dict = field(default_factory=dict)
    retries: int = 1

    def player_stages(self, player: PlayerSpec) -> tuple:
        """The stages run for ``player`` (a player given as measurements has no measure stage)."""
        return tuple(s for s in self.stages if not (s == "measure" and player.measurements))


def _resolve(base: Path, value) -> str | None:
    if value is None:
        return None
    p = Path(value)
    return str(p if p.is_absolute() else (base / p).resolve())


def _settings(doc: dict, path: str) -> dict:
    given = doc.get("settings") or {}
    out = {}
    for stage, defaults in DEFAULT_SETTINGS.items():
        mine = dict(given.get(stage) or {})
        unknown = sorted(set(mine) - set(defaults))
        if unknown:
            raise InputError(f"unknown setting(s) {', '.join(unknown)}", path=path, field=f"$.settings.{stage}",
                             fix=f"use {', '.join(defaults)}")
        out[stage] = {**defaults, **mine}
    s = out["sample"]
    if s["walkers"] is not None and (s["walkers"] < 2 or s["walkers"] % 2):
        raise InputError(f"{s['walkers']} walkers", path=path, field="$.settings.sample.walkers",
                         fix="give an even number (or null for the default)")
    if s["move"] not in ("hmc", "mixed"):
        raise InputError(f"unknown move {s['move']!r}", path=path, field="$.settings.sample.move",
                         fix="use 'hmc' or 'mixed'")
    if s["warmup"] and s["move"] != "hmc":
        raise InputError("a warm-up is for move 'hmc'", path=path, field="$.settings.sample.warmup",
                         fix="set warmup 0 or move 'hmc'")
    m = out["measure"]
    if m["landmarks"] not in LANDMARK_SOURCES:
        raise InputError(f"unknown landmark source {m['landmarks']!r}", path=path,
                         field="$.settings.measure.landmarks", fix=f"use {', '.join(LANDMARK_SOURCES)}")
    if m["hand"] not in ("auto", "left", "right"):
        raise InputError(f"unknown hand {m['hand']!r}", path=path, field="$.settings.measure.hand",
                         fix="use 'auto', 'left' or 'right'")
    if m["sigma_px"] is not None and not (isinstance(m["sigma_px"], (int, float))
                                          and not isinstance(m["sigma_px"], bool) and m["sigma_px"] > 0):
        raise InputError(f"sigma_px {m['sigma_px']!r}", path=path, field="$.settings.measure.sigma_px",
                         fix="give a landmark noise > 0 px, or null for measure's default (per photo)")
    if s["warmup"] and s["warmup"] < 12:
        raise InputError(f"warm-up of {s['warmup']} steps", path=path, field="$.settings.sample.warmup",
                         fix="give 0 (none) or >= 12 steps")
    return out


def _player(base: Path, k: int, p: dict, path: str) -> PlayerSpec:
    where = f"$.players[{k}]"
    name = p["name"]
    if not _NAME.match(name):
        raise InputError(f"player name {name!r} is not a plain folder name", path=path, field=f"{where}.name",
                         fix="use letters, digits, '.', '_' or '-' (at most 64)")
    spec = PlayerSpec(name=name, photos=_resolve(base, p.get("photos")), camera=_resolve(base, p.get("camera")),
                      labels=_resolve(base, p.get("labels")), annotations=_resolve(base, p.get("annotations")),
                      measurements=_resolve(base, p.get("measurements")),
                      neck_file=_resolve(base, p.get("neck_file")))
    if (spec.photos is None) == (spec.measurements is None):
        raise InputError("give either 'photos' or 'measurements'", path=path, field=where)
    if spec.measurements is not None:
        extra = [k for k in ("camera", "labels", "annotations", "neck_file") if getattr(spec, k) is not None]
        if extra:
            raise InputError(f"{', '.join(extra)} belong(s) to a photo folder, not to 'measurements'", path=path,
                             field=f"{where}.{extra[0]}", fix="drop it, or give 'photos' instead")
    if spec.photos is not None:
        if not Path(spec.photos).is_dir():
            raise InputError(f"photo folder {spec.photos} not found", path=path, field=f"{where}.photos",
                             fix="check the path (relative paths are relative to the study file)")
        if spec.neck_file is not None and spec.camera is None:
            # as `vpcalib measure --neck-file`: its poses hold for a known camera
            raise InputError("a neck_file holds poses for a known camera", path=path, field=f"{where}.neck_file",
                             fix="give the player's 'camera' too, or drop 'neck_file'")
    for key in ("camera", "labels", "annotations", "neck_file", "measurements"):
        v = getattr(spec, key)
        if v is not None and not Path(v).is_file():
            raise InputError(f"{key} file {v} not found", path=path, field=f"{where}.{key}",
                             fix="check the path (relative paths are relative to the study file)")
    for key, schema in _SCHEMA_OF.items():
        # a file of another kind (a calibration given as measurements) or one that does not match
        # its schema is bad input of the study: refused here, in one line naming the file, not a
        # failed stage of a study that exits 1
        v = getattr(spec, key)
        if v is not None:
            try:
                read_json(v, schema)
            except InputError as e:
                raise InputError(e.message, path=e.path, field=e.field,
                                 fix=(f"{e.fix}; " if e.fix else "") + f"it is {where}.{key} of {path}") from None
    return spec


#: The player files that are vpcalib JSON files, and their schemas (labels and annotations, CSV or
#: JSON of other tools, are read by the measure stage).
_SCHEMA_OF = {"measurements": "measurements", "camera": "camera", "neck_file": "neck_points"}


def load_study(path) -> Study:
    """Read and check a study file; InputError (before anything runs) if it cannot run.

    Parameters
    ----------
    path : path-like   the study JSON (``data_schema/study.schema.json``)
    """
    path = str(path)
    doc = read_json(path, None)
    if isinstance(doc, dict) and isinstance(doc.get("stages"), list):
        # an unknown stage is the likeliest mistake: name it before the schema's generic message
        bad = [s for s in doc["stages"] if s not in STAGES]
        if bad:
            raise InputError(f"unknown stage(s) {', '.join(map(str, bad))}", path=path, field="$.stages",
                             fix=f"use {', '.join(STAGES)}")
    validate(doc, "study", path=path)
    base = Path(path).resolve().parent
    stages = tuple(s for s in STAGES if s in doc["stages"])
    if len(stages) != len(doc["stages"]):
        raise InputError("a stage is listed twice", path=path, field="$.stages")
    for s in stages:
        need = NEEDS[s]
        if need is not None and need != "measure" and need not in stages:
            raise InputError(f"stage {s!r} needs {need!r}", path=path, field="$.stages", fix=f"add {need!r}")
    players = tuple(_player(base, k, p, path) for k, p in enumerate(doc["players"]))
    names = [p.name for p in players]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"player name(s) {', '.join(dup)} used twice", path=path, field="$.players",
                         fix="give every player its own name (it is the name of its output folder)")
    for k, p in enumerate(players):
        if p.photos is not None and "measure" not in stages:
            raise InputError(f"player {p.name} is a photo folder but the stages have no 'measure'",
                             path=path, field=f"$.players[{k}]", fix="add 'measure' to $.stages")
    return Study(path=str(Path(path).resolve()), players=players, stages=stages,
                 settings=_settings(doc, path), retries=int(doc.get("retries", 1)))


__all__ = ["STAGES", "NEEDS", "DEFAULT_SETTINGS", "PlayerSpec", "Study", "load_study"]
