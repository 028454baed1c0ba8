"""A player's stages as pure functions of (input files, settings) -> output files.

Each stage calls the library functions its ``vpcalib`` command calls
(measure: :func:`vpcalib.measure.folder.measure_folder`; calibrate:
:func:`vpcalib.calibration.outer.fit` and its document; sample:
:func:`vpcalib.posterior.run.sample_posterior` and
:func:`~vpcalib.posterior.summary.summarize_chain`; table:
:func:`vpcalib.core.table.build_table` or, after a sample,
:func:`vpcalib.posterior.predictive.build_posterior_table`) and writes the usual
files into the player's folder::

    OUT/<player>/measurements.json  calibration.json  posterior.h5  posterior.json  table.json
    OUT/<player>/stamps/<stage>.json

A stage's stamp holds the sha256 of its inputs, of its settings and of the
outputs it wrote. :func:`run_stage` skips a stage whose stamp matches (inputs
and settings unchanged, outputs untouched), so rerunning a study redoes only
what changed. Outputs are written atomically and the stamp last, so a stage
killed mid-way leaves no half file and no stamp: it simply runs again. The
sampler is the exception that keeps its work: its HDF5 chain is saved every
step, and a rerun with the same inputs and settings resumes it
(``stamps/sample.started.json`` records which ones began it).

A stage's failure caused by its data (:class:`ValueError`, hence
:class:`~vpcalib.core.errors.InputError`, or ``RuntimeError``) is returned as a
``failed`` :class:`StageResult` with its message; anything else propagates, for
Dask to retry the task elsewhere.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import vpcalib.calibration as cal
from vpcalib.calibration.document import load_calibration
from vpcalib.core.chords import load_library, select
from vpcalib.core.errors import InputError
from vpcalib.core.hand import HandGeometry, hand_from_length
from vpcalib.core.io import read_json, write_json
from vpcalib.core.params import load_params, params_from_doc
from vpcalib.core.solve import LevenbergMarquardt
from vpcalib.core.table import TIP_TOLERANCE_MM, build_table
from vpcalib.measure.folder import MeasureOptions, measure_folder, photos_dir_from
from vpcalib.photos.camera import read_camera
from vpcalib.posterior.predictive import build_posterior_table
from vpcalib.posterior.run import sample_posterior
from vpcalib.posterior.summary import load_draws, summarize_chain
from vpcalib.sampling.chain import SamplerSettings, read_metadata
from vpcalib.sampling.warmup import WarmupSettings, windows_for
from vpcalib.study.spec import STAGES, PlayerSpec, Study

#: Output files of each stage, relative to the player's folder.
OUTPUTS = {"measure": ("measurements.json",), "calibrate": ("calibration.json",),
           "sample": ("posterior.h5", "posterior.json"), "table": ("table.json",)}
STAMP_DIR = "stamps"


@dataclass(frozen=True)
class StageResult:
    """What one stage of one player did.

    Attributes
    ----------
    player, stage : str
    status : str          'ran', 'up-to-date' (skipped: stamp matches), 'failed' or 'blocked'
                          (an earlier stage failed)
    seconds : float       wall time of this call
    message : str         one line: what it wrote, or why it failed
    outputs : dict        output name -> absolute path (ran / up-to-date)
    host, pid : str, int  where it ran
    resumed : bool        the sampler continued a stored chain
    """

    player: str
    stage: str
    status: str
    seconds: float = 0.0
    message: str = ""
    outputs: dict = field(default_factory=dict)
    host: str = ""
    pid: int = 0
    resumed: bool = False

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------ hashes, stamps

def sha256_file(path) -> str:
    """sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_tree(folder) -> str:
    """sha256 (hex) of a folder: every file's relative path and content, in sorted order."""
    folder = Path(folder)
    h = hashlib.sha256()
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(folder)).encode() + b"\0" + sha256_file(p).encode())
    return h.hexdigest()


def sha256_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def player_dir(out_dir, player: PlayerSpec) -> Path:
    return Path(out_dir) / player.name


def measurements_path(out_dir, player: PlayerSpec) -> Path:
    return Path(player.measurements) if player.measurements else player_dir(out_dir, player) / "measurements.json"


def stage_inputs(study: Study, player: PlayerSpec, stage: str, out_dir) -> dict:
    """Input label -> path (file or folder) that ``stage`` of ``player`` reads."""
    d = player_dir(out_dir, player)
    if stage == "measure":
        got = {"photos": player.photos, "camera": player.camera, "labels": player.labels,
               "annotations": player.annotations, "neck_file": player.neck_file}
        return {k: v for k, v in got.items() if v is not None}
    if stage == "calibrate":
        return {"measurements": str(measurements_path(out_dir, player))}
    if stage == "sample":
        return {"calibration": str(d / "calibration.json")}
    if stage == "table":
        ins = {"calibration": str(d / "calibration.json")}
        if "sample" in study.stages:
            ins["posterior"] = str(d / "posterior.json")
        return ins
    raise ValueError(f"unknown stage {stage!r}")


def input_hashes(inputs: dict) -> dict:
    """label -> sha256 of each input (InputError if one is missing)."""
    out = {}
    for k, p in inputs.items():
        if Path(p).is_dir():
            out[k] = sha256_tree(p)
        elif Path(p).is_file():
            out[k] = sha256_file(p)
        else:
            raise InputError(f"{k} not found (an earlier stage did not write it)", path=str(p))
    return out


def _stamp_path(d: Path, stage: str) -> Path:
    return d / STAMP_DIR / f"{stage}.json"


def read_stamp(d: Path, stage: str) -> dict | None:
    p = _stamp_path(d, stage)
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def is_up_to_date(d: Path, stage: str, in_hashes: dict, settings_sha: str) -> bool:
    """The stamp says these inputs and settings made the outputs now on disk."""
    st = read_stamp(d, stage)
    if not st or st.get("inputs") != in_hashes or st.get("settings") != settings_sha:
        return False
    for rel, sha in (st.get("outputs") or {}).items():
        p = d / rel
        if not p.is_file() or sha256_file(p) != sha:
            return False
    return set(st.get("outputs") or {}) == set(OUTPUTS[stage])


def _write_stamp(d: Path, stage: str, in_hashes: dict, settings_sha: str, seconds: float, **extra) -> None:
    doc = {"format": "vpcalib.study_stamp", "version": 1, "stage": stage, "inputs": in_hashes,
           "settings": settings_sha, "outputs": {rel: sha256_file(d / rel) for rel in OUTPUTS[stage]},
           "seconds": seconds, "finished_unix": time.time(), "host": socket.gethostname(), "pid": os.getpid(),
           **extra}
    write_json(_stamp_path(d, stage), doc, None)


# ------------------------------------------------------------------ the stages

def measure_options(player: PlayerSpec, s: dict) -> MeasureOptions:
    """The :class:`MeasureOptions` of ``vpcalib measure`` with the study's measure settings ``s``."""
    return MeasureOptions(chords=s["chords"], hand_length_mm=float(s["hand_length_mm"]),
                          fit_segments=bool(s["fit_segments"]), annotations=player.annotations,
                          labels=player.labels, detect=bool(s["detect"]), sigma_px=None if s["sigma_px"] is None else float(s["sigma_px"]),
                          landmarks=s["landmarks"], neck_file=player.neck_file, hand=s["hand"])


def do_measure(player: PlayerSpec, d: Path, s: dict) -> str:
    """Photos -> measurements.json (as ``vpcalib measure``; no camera: EXIF or fitted intrinsics)."""
    camera = read_camera(player.camera) if player.camera else None
    doc = measure_folder(player.photos, camera, measure_options(player, s))
    failed = [p for p in doc["photos"] if p["status"] == "failed"]
    n_ok = len(doc["photos"]) - len(failed)
    if not n_ok:
        # as `vpcalib measure`: no measurements file of 0 photos
        first = failed[0].get("message", "") if failed else "no photos"
        raise InputError(f"none of the {len(doc['photos'])} photos could be measured (first: {first})",
                         path=player.photos, fix="check the labels, the markers or annotations, and the camera")
    doc["photos_dir"] = photos_dir_from(player.photos, d / "measurements.json")   # as `vpcalib measure`
    write_json(d / "measurements.json", doc, "measurements")
    return f"{n_ok} of {len(doc['photos'])} photos measured"


def do_calibrate(meas_path: Path, d: Path, s: dict) -> str:
    """measurements.json -> calibration.json (as ``vpcalib calibrate``)."""
    meas = read_json(meas_path, "measurements")
    cfg = cal.make_config(s["config"])
    if s["max_iter"] is not None:
        cfg["max_iter"] = int(s["max_iter"])
    hold = s["holdout"] or cfg.get("holdout") or []
    hold_idx = cal.holdout_indices(meas, hold, int(s["seed"])) if hold else []
    cfg["holdout"] = sorted({meas["photos"][k]["chord"] for k in hold_idx})
    warnings: list = []
    problem = cal.build_problem(meas, cfg, path=str(meas_path), exclude=hold_idx, warnings=warnings)
    result = cal.fit(problem)
    if not result.converged:
        warnings.append(f"outer fit did not converge: {result.message}")
    holdout = None
    if hold_idx:
        holdout = cal.evaluate_holdout(meas, hold_idx, result.params, load_params(cfg["reference"]),
                                       path=str(meas_path), solver=problem.info.solver,
                                       batch_size=problem.n_photos)
    doc = cal.result_document(result, meas, measurements_path=str(meas_path), holdout=holdout,
                              warnings=warnings, holdout_photos=hold_idx)
    write_json(d / "calibration.json", doc, "calibration")
    # the study's summary line says what `vpcalib calibrate` prints: misfit, unpressed chords
    flags = cal.calibration_flags(doc)
    return (f"{'converged' if result.converged else 'NOT converged'} after {result.iterations} iterations, "
            f"loss {result.loss_initial:.4g} -> {result.loss:.4g}" + "".join(f"; {f}" for f in flags))


def _sampler_settings(s: dict) -> SamplerSettings:
    return SamplerSettings(max_steps=int(s["steps"]), check_every=int(s["check_every"]),
                           tau_factor=float(s["tau_factor"]), seed=int(s["seed"]), progress=False)


def do_sample(d: Path, s: dict, resume: bool) -> str:
    """calibration.json -> posterior.h5 + posterior.json (as ``vpcalib sample`` + ``summarize``).

    One process per chain: the study runs one worker per core already.
    """
    calib = load_calibration(d / "calibration.json")
    warmup = WarmupSettings(windows=windows_for(int(s["warmup"]))) if s["move"] == "hmc" else None
    rep = sample_posterior(calib, d / "posterior.h5", _sampler_settings(s), n_walkers=s["walkers"],
                           resume=resume, init_scale=float(s["init_scale"]), move=s["move"], warmup=warmup,
                           workers=1)
    if rep.stopped_by == "interrupted":
        raise RuntimeError("the sampler was interrupted; rerun the study to resume it")
    doc = summarize_chain(d / "posterior.h5", n_draws=int(s["summary_draws"]))
    write_json(d / "posterior.json", doc, "posterior_summary")
    return (f"{rep.n_steps} steps x {rep.n_walkers} walkers ({rep.steps_this_run} this run), acceptance "
            f"{rep.acceptance:.2f}; {doc['convergence']['message']}")


def do_table(d: Path, s: dict, with_posterior: bool) -> str:
    """calibration.json (and posterior.json) -> table.json (as ``vpcalib table --params ...``)."""
    lib = load_library(s["chords"])
    if s["select"]:
        lib = select(lib, list(s["select"]), path=str(s["chords"]))
    if with_posterior:
        draws = load_draws(d / "posterior.json", n_draws=int(s["draws"]), seed=int(s["seed"]))
        table = build_posterior_table(lib, draws, source=str(s["chords"]))
    else:
        src = str(d / "calibration.json")
        doc = read_json(src, None)
        params = params_from_doc(doc, src)
        hand_doc = doc.get("hand")
        hand = HandGeometry.from_json(hand_doc) if isinstance(hand_doc, dict) and "segments_mm" in hand_doc \
            else hand_from_length()
        table = build_table(lib, params, hand, solver=LevenbergMarquardt(), tip_tolerance_mm=TIP_TOLERANCE_MM,
                            source=str(s["chords"]), params_source=src)
    write_json(d / "table.json", table, "pose_table")
    n_ok = sum(e["status"] == "ok" for e in table["positions"])
    return f"{n_ok} of {len(table['positions'])} positions ok"


def _sample_resumable(d: Path, in_hashes: dict, settings_sha: str) -> bool:
    """A stored chain was started by these inputs and settings and is readable."""
    started = read_stamp(d, "sample.started")
    if not started or started.get("inputs") != in_hashes or started.get("settings") != settings_sha:
        return False
    try:
        read_metadata(d / "posterior.h5")
    except Exception:       # a chain torn by a killed process: start afresh
        return False
    return True


def run_stage(study: Study, player: PlayerSpec, stage: str, out_dir) -> StageResult:
    """Run (or skip, if up to date) one stage of one player; the unit of work of a study.

    Deterministic for its inputs and settings: the same call in one process
    or on a Dask worker writes the same files.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}")
    t0 = time.perf_counter()
    d = player_dir(out_dir, player)
    d.mkdir(parents=True, exist_ok=True)
    s = study.settings[stage]
    base = dict(player=player.name, stage=stage, host=socket.gethostname(), pid=os.getpid())
    resumed = False
    try:
        in_hashes = input_hashes(stage_inputs(study, player, stage, out_dir))
        settings_sha = sha256_json(s)
        outputs = {rel: str(d / rel) for rel in OUTPUTS[stage]}
        if is_up_to_date(d, stage, in_hashes, settings_sha):
            return StageResult(status="up-to-date", seconds=time.perf_counter() - t0, message="up to date",
                               outputs=outputs, **base)
        stamp = _stamp_path(d, stage)
        if stamp.exists():
            stamp.unlink()          # outputs about to change: the old stamp no longer holds
        if stage == "measure":
            msg = do_measure(player, d, s)
        elif stage == "calibrate":
            msg = do_calibrate(measurements_path(out_dir, player), d, s)
        elif stage == "sample":
            resumed = _sample_resumable(d, in_hashes, settings_sha)
            if not resumed:
                for rel in OUTPUTS["sample"]:
                    (d / rel).unlink(missing_ok=True)
                write_json(_stamp_path(d, "sample.started"),
                           {"inputs": in_hashes, "settings": settings_sha, "pid": os.getpid(),
                            "host": socket.gethostname(), "started_unix": time.time()}, None)
            msg = do_sample(d, s, resumed)
        else:
            msg = do_table(d, s, "sample" in study.stages)
        dt = time.perf_counter() - t0
        _write_stamp(d, stage, in_hashes, settings_sha, dt)
        (d / STAMP_DIR / f"{stage}.error.json").unlink(missing_ok=True)
        return StageResult(status="ran", seconds=dt, message=msg, outputs=outputs, resumed=resumed, **base)
    except (ValueError, RuntimeError) as e:
        # bad data: recorded, and the study goes on with the other players
        msg = e.one_line() if isinstance(e, InputError) else f"{type(e).__name__}: {e}"
        record_error(out_dir, player, stage, msg, traceback.format_exc(limit=-3))
        return StageResult(status="failed", seconds=time.perf_counter() - t0, message=msg, **base)


def record_error(out_dir, player: PlayerSpec, stage: str, message: str, tb: str = "") -> Path:
    """Write ``OUT/<player>/stamps/<stage>.error.json`` (message, traceback, time); return its path."""
    p = player_dir(out_dir, player) / STAMP_DIR / f"{stage}.error.json"
    write_json(p, {"stage": stage, "error": message, "traceback": tb, "unix": time.time()}, None)
    return p


def blocked(player: PlayerSpec, stage: str, why: str) -> StageResult:
    """The result of a stage not run because an earlier one failed."""
    return StageResult(player=player.name, stage=stage, status="blocked", message=why)


__all__ = ["OUTPUTS", "StageResult", "run_stage", "measure_options", "record_error", "blocked", "player_dir", "measurements_path",
           "stage_inputs", "input_hashes", "is_up_to_date", "read_stamp", "sha256_file", "sha256_tree",
           "sha256_json"]
