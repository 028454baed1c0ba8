"""The whole pipeline on a built-in synthetic player, as library functions.

:func:`run_demo` calls each stage's own library function in pipeline order
(DESIGN §8), writing every file a user would write with the CLI::

    photos/  (vpcalib synth)      -> camera.json (vpcalib camera)
    measurements.json (measure)   -> calibration.json (calibrate)
    posterior.h5, posterior.json (sample, summarize)
    table.json (table)            -> frames.json, animation.gif (animate)
    report/report.html, report.pdf (report)

Each stage prints one progress line when it starts and one when it ends, is
deterministic for the seed, and is skipped with a visible ``stage not
available: <reason>`` line when its module is missing (the rest goes on when
it can). The demo ends with the headline numbers (:class:`Headline`), also
written to ``summary.json``.

Synthetic truth enters in two places only, both marked: the measured photos
get ``diagnostics.synthetic_truth`` (the true angles, for the held-out error
against the truth), and the report compares the calibrated θ with the
player's θ. No stage reads the truth otherwise.
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

import vpcalib.calibration as cal
from vpcalib.calibration.document import load_calibration
from vpcalib.calibration.evaluate import measured_vs_true, parameter_recovery
from vpcalib.calibration.goodness import fit_summary
from vpcalib.core.chords import load_library, select
from vpcalib.core.hand import DEFAULT_HAND_LENGTH_MM
from vpcalib.core.io import read_json, write_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.core.params import load_params
from vpcalib.core.player import default_player
from vpcalib.core.table import build_table
from vpcalib.measure.folder import MeasureOptions, measure_folder
from vpcalib.motion.animate import (
    animate_progression,
    frames_to_json,
    load_progression,
    load_table,
    paper_motion,
)
from vpcalib.photos.board import BoardSpec
from vpcalib.photos.camera import calibrate_charuco, read_camera, write_camera
from vpcalib.photos.image_io import list_images
from vpcalib.photos.render_cv import renderer_for, write_video
from vpcalib.photos.synth import default_camera, render_synthetic_set
from vpcalib.posterior.predictive import build_posterior_table
from vpcalib.posterior.run import sample_posterior
from vpcalib.posterior.summary import load_draws, summarize_chain
from vpcalib.report.build import build_report
from vpcalib.sampling.chain import SamplerSettings
from vpcalib.sampling.warmup import WarmupSettings, windows_for

#: Chords of the full demo: open and barre shapes spread over the neck; the
#: last ``holdout`` of them are held out of the calibration.
FULL_CHORDS = ("C", "G", "D", "A", "E", "Am", "Em", "Dm", "C7", "G7", "A7", "E7", "Cmaj7", "Fmaj7",
               "Am7", "Dm7")
SMALL_CHORDS = ("C", "G", "D", "A", "E", "Am", "Em", "Dm", "A7", "E7")


@dataclass(frozen=True)
class DemoSettings:
    """Size of the demo run.

    Attributes
    ----------
    chords : tuple of str         position ids photographed (one photo each)
    holdout : tuple of str        of those, the ones held out of the calibration
    board_views : int             ChArUco board photos for the camera calibration
    image_size : (int, int)       photo size, px (width, height)
    seed : int                    photos, noise, hold-out and sampler seed
    sample_steps : int            emcee step budget
    warmup_steps : int            HMC warm-up steps before the chain (0: none)
    tau_factor : float            chain "converged" at this many autocorrelation times
    walkers : int or None         emcee walkers (None: the sampler's default)
    workers : int or "auto"       processes sharing each log-posterior evaluation (one per core)
    draws : int                   posterior draws kept for the predictive table
    progression : str             animated progression (NAME:SECONDS ...)
    fps : float                   animation frame rate
    max_iter : int                outer calibration iterations
    """

    chords: tuple = FULL_CHORDS
    holdout: tuple = ("A7", "Fmaj7", "Dm7")
    board_views: int = 10
    image_size: tuple = (1280, 960)
    seed: int = 0
    sample_steps: int = 600
    warmup_steps: int = 80
    tau_factor: float = 50.0
    walkers: int | None = None
    workers: int | str = "auto"
    draws: int = 32
    progression: str = "C:1 Am:1 Dm:1 G:1"
    fps: float = 15.0
    max_iter: int = 40

    @staticmethod
    def full(seed: int = 0) -> "DemoSettings":
        return DemoSettings(seed=seed)

    @staticmethod
    def small(seed: int = 0) -> "DemoSettings":
        """The reduced demo (for the test): fewer chords, photos and steps."""
        return DemoSettings(chords=SMALL_CHORDS, holdout=("A7", "E7"), board_views=6,
                            image_size=(1280, 960), seed=seed, sample_steps=60, warmup_steps=24,
                            tau_factor=50.0,
                            draws=16, progression="C:0.6 Am:0.6 G:0.6", fps=10.0, max_iter=25)


@dataclass(frozen=True)
class Headline:
    """The demo's headline numbers (None where the stage did not run).

    camera_rms_px : ChArUco reprojection RMS of the camera calibration
    angle_rms_deg : measured joint angles vs the true ones, RMS over every DOF of every shot
        (the measurement stage's tolerance)
    angle_rms_seen_deg : the same over the DOFs some view of the shot shows (the joint's
        landmark and the next one out visible)
    reproj_rms_px : median per-photo landmark reprojection RMS of the measurement fits
    fit_rms_deg : calibrated minima vs measured angles on the fitted photos
    heldout_rms_deg : predicted vs measured angles on held-out chords
    heldout_rms_deg_truth : predicted vs true angles on held-out chords
    heldout_rms_deg_reference : the reference (paper) preset vs measured, held-out chords
    a0_rms_deg : calibrated vs true relaxed angles a0, RMS over the determined entries
    theta_within_2se : fraction of determined θ entries within 2 standard errors of the truth
    posterior_coverage_95 : fraction of θ entries whose 95 % interval holds the truth
    posterior_converged : the chain met its convergence criterion
    """

    camera_rms_px: float | None = None
    angle_rms_deg: float | None = None
    angle_rms_seen_deg: float | None = None
    reproj_rms_px: float | None = None
    fit_rms_deg: float | None = None
    heldout_rms_deg: float | None = None
    heldout_rms_deg_truth: float | None = None
    heldout_rms_deg_reference: float | None = None
    a0_rms_deg: float | None = None
    theta_within_2se: float | None = None
    posterior_coverage_95: float | None = None
    posterior_converged: bool | None = None

    def lines(self) -> list:
        def f(v, unit, fmt=".2f"):
            return "n/a" if v is None else f"{v:{fmt}}{unit}"

        return [f"camera RMS            {f(self.camera_rms_px, ' px', '.3f')}",
                f"angle RMS (measured vs true)  {f(self.angle_rms_deg, ' deg')}"
                f" on all DOFs, {f(self.angle_rms_seen_deg, ' deg')} on those in view"
                f" (landmark reprojection {f(self.reproj_rms_px, ' px')})",
                f"calibration fit RMS   {f(self.fit_rms_deg, ' deg')}",
                f"held-out error        {f(self.heldout_rms_deg, ' deg')} vs measured, "
                f"{f(self.heldout_rms_deg_truth, ' deg')} vs true "
                f"(paper preset: {f(self.heldout_rms_deg_reference, ' deg')})",
                f"parameter recovery    a0 RMS {f(self.a0_rms_deg, ' deg')}, "
                f"{f(None if self.theta_within_2se is None else 100 * self.theta_within_2se, ' %', '.0f')}"
                f" of determined θ within 2 SE; posterior 95 % coverage "
                f"{f(None if self.posterior_coverage_95 is None else 100 * self.posterior_coverage_95, ' %', '.0f')}"
                f" ({'converged' if self.posterior_converged else 'not converged' if self.posterior_converged is not None else 'n/a'})"]


@dataclass
class DemoResult:
    """What :func:`run_demo` wrote: paths by name, headline, stage log."""

    out_dir: Path
    files: dict = field(default_factory=dict)
    headline: Headline = Headline()
    stages: list = field(default_factory=list)       # (name, status, seconds, message)
    wall_s: float = 0.0

    @property
    def report_html(self):
        return self.files.get("report_html")


def _printer(stream=None) -> Callable[[str], None]:
    stream = stream or sys.stderr

    def say(msg: str) -> None:
        print(msg, file=stream, flush=True)

    return say


# --------------------------------------------------------------------------- stages

def stage_synth(out: Path, s: DemoSettings, say) -> dict:
    """Render the default player's chord photos and ChArUco board photos."""

    player = default_player()
    lib = select(load_library("builtin"), list(s.chords))
    last = [0.0]

    def progress(k, n):
        if time.perf_counter() - last[0] > 5.0 or k == n:
            last[0] = time.perf_counter()
            say(f"    rendered {k}/{n} photos")

    res = render_synthetic_set(player, lib, out / "photos", s.seed, camera=default_camera(tuple(s.image_size)),
                               n_board_views=s.board_views, progress=progress)
    for cid, why in res.skipped:
        say(f"    skipped {cid}: {why}")
    return {"truth": str(out / "photos" / "truth.json"), "photos": str(out / "photos"),
            "_msg": f"{len(res.chord_images)} chord photos, {len(res.board_images)} board photos"}


def stage_camera(out: Path, s: DemoSettings, say) -> dict:
    """Calibrate the camera from the board photos."""

    res = calibrate_charuco(list_images(out / "photos" / "board"), BoardSpec())
    for m in res.messages:
        say(f"    {m}")
    if res.camera is None:
        raise RuntimeError("camera calibration failed: too few board views")
    if res.refused:
        say(f"    WARNING: {res.refused} (camera.json marked pinned: false)")
    write_camera(out / "camera.json", res.camera)
    return {"camera": str(out / "camera.json"), "_msg": f"RMS {res.rms_px:.3f} px over {sum(v.ok for v in res.views)} views"}


def stage_measure(out: Path, s: DemoSettings, say) -> dict:
    """Detect the landmark markers and fit each photo; add the synthetic truth."""

    camera = read_camera(out / "camera.json")
    doc = measure_folder(out / "photos", camera, MeasureOptions(),
                         progress=lambda line: say(f"    {line}"))
    attach_synthetic_truth(doc, read_json(out / "photos" / "truth.json", "synth_truth"))
    write_json(out / "measurements.json", doc, "measurements")
    n_ok = sum(p["status"] != "failed" for p in doc["photos"])
    return {"measurements": str(out / "measurements.json"),
            "_msg": f"{n_ok} of {len(doc['photos'])} photos fitted"}


def attach_synthetic_truth(measurements: dict, truth: dict) -> None:
    """Put each photo's true a and palm into ``diagnostics.synthetic_truth``.

    Only for synthetic sets: the calibration stage then reports the held-out
    error against the truth as well as against the measurement.
    """
    by_image = {Path(p["image"]).name: p for p in truth["photos"]}
    for p in measurements["photos"]:
        t = by_image.get(Path(p["image"]).name)
        if t is not None and p.get("status") != "failed":
            p.setdefault("diagnostics", {})["synthetic_truth"] = {"a": t["a"], "palm": t["palm"]}


def stage_calibrate(out: Path, s: DemoSettings, say) -> dict:
    """Fit θ to the measured photos, holding out ``s.holdout``; evaluate them."""

    mpath = out / "measurements.json"
    meas = read_json(mpath, "measurements")
    cfg = cal.make_config({"max_iter": s.max_iter})
    present = {p["chord"] for p in meas["photos"] if p.get("status") == "ok"}
    hold = [c for c in s.holdout if c in present]
    hold_idx = cal.holdout_indices(meas, hold, s.seed) if hold else []
    cfg["holdout"] = sorted(hold)
    warnings: list = []
    problem = cal.build_problem(meas, cfg, path=str(mpath), exclude=hold_idx, warnings=warnings)
    for w in warnings:
        say(f"    warning: {w}")
    say(f"    {len(problem.theta_names)} parameters on {problem.n_photos} photos; {len(hold_idx)} held out")
    last = [time.perf_counter()]

    def progress(it, loss, lam, accepted):
        if time.perf_counter() - last[0] > 5.0:
            last[0] = time.perf_counter()
            say(f"    iteration {it}: loss {loss:.5g}")

    result = cal.fit(problem, progress=progress)
    if not result.converged:
        warnings.append(f"outer fit did not converge: {result.message}")
    holdout = cal.evaluate_holdout(meas, hold_idx, result.params, load_params(cfg["reference"]),
                                   path=str(mpath), solver=problem.info.solver,
                                   batch_size=problem.n_photos) if hold_idx else None
    doc = cal.result_document(result, meas, measurements_path=str(mpath), holdout=holdout,
                              warnings=warnings, holdout_photos=hold_idx)
    write_json(out / "calibration.json", doc, "calibration")
    for w in doc["warnings"]:
        if w not in warnings:               # what the document flagged: a misfit, an unusable model
            say(f"    WARNING: {w}")
    return {"calibration": str(out / "calibration.json"),
            "_msg": f"{'converged' if result.converged else 'NOT converged'} after {result.iterations} "
                    f"iterations, loss {result.loss_initial:.4g} -> {result.loss:.4g}; "
                    f"{fit_summary(doc['fit_quality'])}"}


def stage_sample(out: Path, s: DemoSettings, say) -> dict:
    """A short emcee chain from the calibration optimum, then its summary."""

    calib = load_calibration(out / "calibration.json")
    chain = out / "posterior.h5"
    if chain.exists():
        chain.unlink()          # a fresh, seeded chain: the demo is deterministic (for given workers)
    settings = SamplerSettings(max_steps=s.sample_steps, check_every=max(20, min(50, s.sample_steps // 6)),
                               tau_factor=s.tau_factor, seed=s.seed, progress=False)
    last = [time.perf_counter()]

    def on_step(n):
        if time.perf_counter() - last[0] > 10.0 or n == s.sample_steps:
            last[0] = time.perf_counter()
            say(f"    step {n}/{s.sample_steps}")

    rep = sample_posterior(calib, chain, settings, n_walkers=s.walkers, on_step=on_step,
                           warmup=WarmupSettings(windows=windows_for(s.warmup_steps)), workers=s.workers)
    if rep.extra.get("warmup_steps"):
        say(f"    warm-up {rep.extra['warmup_steps']} steps in {rep.extra['warmup_s']:.1f} s")
    # Converged: the summary's own burn-in (2 τ) and thinning; otherwise τ is
    # not reliably known, so burn-in is the first half and nothing is thinned.
    doc = summarize_chain(chain, discard=None if rep.converged else rep.n_steps // 2,
                          thin=None if rep.converged else 1, n_draws=max(s.draws, 2), seed=s.seed)
    write_json(out / "posterior.json", doc, "posterior_summary")
    return {"chain": str(chain), "posterior": str(out / "posterior.json"),
            "_msg": f"{rep.n_steps} steps x {rep.n_walkers} walkers, acceptance {rep.acceptance:.2f}; "
                    f"{doc['convergence']['message']}"}


def stage_table(out: Path, s: DemoSettings, say, files: dict) -> dict:
    """The pose table of the photographed chords: posterior-predictive if a
    posterior exists, else at the calibrated θ."""

    lib = select(load_library("builtin"), list(dict.fromkeys(s.chords)))
    if "posterior" in files:
        draws = load_draws(files["posterior"], n_draws=s.draws, seed=s.seed)
        table = build_posterior_table(lib, draws)
        kind = f"posterior-predictive ({draws.theta.shape[0]} draws)"
    else:
        calib = load_calibration(out / "calibration.json")
        table = build_table(lib, calib.params, calib.hand, source="builtin",
                            params_source=str(out / "calibration.json"))
        kind = "at the calibrated θ"
    write_json(out / "table.json", table, "pose_table")
    n_ok = sum(e["status"] == "ok" for e in table["positions"])
    return {"table": str(out / "table.json"), "_msg": f"{n_ok} of {len(table['positions'])} chords ok, {kind}"}


def stage_animate(out: Path, s: DemoSettings, say) -> dict:
    """Frames of the progression (paper eqs. 4-6) and a small GIF preview."""

    table = load_table(out / "table.json")
    prog = load_progression(s.progression)
    motion = paper_motion()
    frames, _, _ = animate_progression(table, prog, s.fps, motion, table_path=str(out / "table.json"))
    write_json(out / "frames.json", frames_to_json(frames, prog, s.fps, motion, str(out / "table.json")),
               "frames")
    files = {"frames": str(out / "frames.json")}
    try:
        neck = NeckGeometry.from_json(table["neck"])
        r = renderer_for(np.asarray(frames.landmarks_mm), neck, 480, 360, DEFAULT_HAND_LENGTH_MM)
        write_video(out / "animation.mp4", r.render_all(frames.landmarks_mm, reuse_buffer=True), s.fps)
        files["video"] = str(out / "animation.mp4")
    except Exception as e:  # the preview is optional; frames.json is the product
        say(f"    no video preview: {e}")
    files["_msg"] = f"{int(np.asarray(frames.t_s).shape[0])} frames of {' '.join(prog.chords)}"
    return files


def stage_report(out: Path, s: DemoSettings, say, files: dict) -> dict:
    """The HTML + PDF report of everything above."""

    rep = build_report(out / "report", measurements=files.get("measurements"),
                       calibration=files.get("calibration"), posterior=files.get("posterior"),
                       chain=files.get("chain"), truth=files.get("truth"), table=files.get("table"),
                       frames=files.get("frames"), photos=files.get("photos"),
                       progression=s.progression, progress=say)
    return {"report_html": str(rep.html), "report_pdf": str(rep.pdf),
            "_msg": f"{len(rep.figures)} figures, {len(rep.skipped)} sections skipped"}


# --------------------------------------------------------------------------- headline

def headline_numbers(files: dict) -> Headline:
    """Headline numbers from the files the demo wrote (those that exist)."""

    h = {}
    if "camera" in files:
        h["camera_rms_px"] = float(read_json(files["camera"], "camera").get("rms_px", float("nan")))
    if "measurements" in files and "truth" in files:
        m = read_json(files["measurements"], "measurements")
        t = read_json(files["truth"], "synth_truth")
        cmp = measured_vs_true(m, t)
        if cmp["n"]:
            h["angle_rms_deg"] = cmp["rms_deg"]
            h["angle_rms_seen_deg"] = cmp["rms_deg_seen"]
            h["reproj_rms_px"] = cmp["reproj_median_px"]
    if "calibration" in files:
        c = read_json(files["calibration"], "calibration")
        res = [r["rms_deg"] for r in c["residuals"]]
        h["fit_rms_deg"] = float(np.sqrt(np.mean(np.square(res)))) if res else None
        sm = (c.get("holdout") or {}).get("summary") or {}
        h["heldout_rms_deg"] = sm.get("rms_deg_vs_measured")
        h["heldout_rms_deg_truth"] = sm.get("rms_deg_vs_truth")
        h["heldout_rms_deg_reference"] = sm.get("rms_deg_vs_measured_reference")
        if "truth" in files:
            rec = parameter_recovery(c, read_json(files["truth"], "synth_truth")["player"],
                                     read_json(files["posterior"], "posterior_summary")
                                     if "posterior" in files else None)
            h.update(a0_rms_deg=rec["a0_rms_deg"], theta_within_2se=rec["within_2se"],
                     posterior_coverage_95=rec.get("coverage_95"))
    if "posterior" in files:
        h["posterior_converged"] = bool(read_json(files["posterior"], "posterior_summary")
                                        ["convergence"]["converged"])
    return Headline(**h)


# --------------------------------------------------------------------------- driver

STAGES = ("synth", "camera", "measure", "calibrate", "sample", "table", "animate", "report")
#: Which earlier outputs each stage needs (by files key).
_NEEDS = {"camera": ("photos",), "measure": ("camera",), "calibrate": ("measurements",),
          "sample": ("calibration",), "table": ("calibration",), "animate": ("table",), "report": ()}


def run_demo(out_dir, settings: DemoSettings = DemoSettings(), *, say: Callable | None = None,
             stages=STAGES) -> DemoResult:
    """Run the pipeline into ``out_dir``; return what was written and the headline.

    Parameters
    ----------
    out_dir : path                 created if missing; its files are overwritten
    settings : DemoSettings        :meth:`DemoSettings.full` or :meth:`DemoSettings.small`
    say : callable(str), optional  progress lines (default: stderr)
    stages : iterable of str       a subset of :data:`STAGES` (the others are skipped)
    """
    say = say or _printer()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = DemoResult(out)
    t_all = time.perf_counter()
    funcs = {"synth": lambda: stage_synth(out, settings, say),
             "camera": lambda: stage_camera(out, settings, say),
             "measure": lambda: stage_measure(out, settings, say),
             "calibrate": lambda: stage_calibrate(out, settings, say),
             "sample": lambda: stage_sample(out, settings, say),
             "table": lambda: stage_table(out, settings, say, res.files),
             "animate": lambda: stage_animate(out, settings, say),
             "report": lambda: stage_report(out, settings, say, res.files)}
    wanted = set(stages)
    for k, name in enumerate(STAGES, 1):
        if name not in wanted:
            _adopt(out, name, res.files)   # earlier output of a stage not rerun, if any
            continue
        missing = [n for n in _NEEDS.get(name, ()) if n not in res.files]
        if missing:
            msg = f"needs {', '.join(missing)} from an earlier stage"
            say(f"[{k}/{len(STAGES)}] {name}: stage not available: {msg}")
            res.stages.append((name, "skipped", 0.0, msg))
            continue
        say(f"[{k}/{len(STAGES)}] {name} ...")
        t0 = time.perf_counter()
        try:
            got = funcs[name]()
        except (ModuleNotFoundError, ImportError) as e:
            msg = f"{e}"
            say(f"[{k}/{len(STAGES)}] {name}: stage not available: {msg}")
            res.stages.append((name, "skipped", time.perf_counter() - t0, msg))
            continue
        except (ValueError, RuntimeError) as e:
            # InputError is a ValueError: one line, and the later stages say
            # what they miss; the exit status is then non-zero.
            msg = e.one_line() if hasattr(e, "one_line") else f"{type(e).__name__}: {e}"
            say(f"[{k}/{len(STAGES)}] {name}: FAILED: {msg}")
            res.stages.append((name, "failed", time.perf_counter() - t0, msg))
            continue
        dt = time.perf_counter() - t0
        msg = got.pop("_msg", "")
        res.files.update(got)
        res.stages.append((name, "ok", dt, msg))
        say(f"[{k}/{len(STAGES)}] {name}: {msg} ({dt:.1f} s)")
    res.headline = headline_numbers(res.files)
    res.wall_s = time.perf_counter() - t_all
    _write_summary(out / "summary.json", res, settings)
    res.files["summary"] = str(out / "summary.json")
    return res


_OUTPUTS = {"synth": {"truth": "photos/truth.json", "photos": "photos"}, "camera": {"camera": "camera.json"},
            "measure": {"measurements": "measurements.json"}, "calibrate": {"calibration": "calibration.json"},
            "sample": {"chain": "posterior.h5", "posterior": "posterior.json"}, "table": {"table": "table.json"},
            "animate": {"frames": "frames.json"}}


def _adopt(out: Path, name: str, files: dict) -> None:
    """Use the files a stage wrote in an earlier run (when ``stages`` skips it)."""
    for key, rel in _OUTPUTS.get(name, {}).items():
        if (out / rel).exists():
            files[key] = str(out / rel)


def _write_summary(path: Path, res: DemoResult, settings: DemoSettings) -> None:
    doc = {"format": "vpcalib.demo_summary", "version": 1,
           "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(settings).items()},
           "headline": asdict(res.headline), "files": dict(res.files), "wall_s": res.wall_s,
           "stages": [{"name": n, "status": st, "seconds": dt, "message": m} for n, st, dt, m in res.stages]}
    write_json(path, doc, "demo_summary")


def format_result(res: DemoResult) -> str:
    """The closing lines: where the report is, and the headline numbers."""
    lines = [f"demo finished in {res.wall_s:.0f} s; outputs in {res.out_dir}/"]
    if res.report_html:
        lines.append(f"report: {res.report_html}  (PDF: {res.files.get('report_pdf')})")
    for n, st, _, m in res.stages:
        if st != "ok":
            lines.append(f"stage {'failed' if st == 'failed' else 'not available'}: {n} ({m})")
    lines += ["headline numbers:"] + ["  " + ln for ln in res.headline.lines()]
    return "\n".join(lines)


__all__ = ["DemoSettings", "Headline", "DemoResult", "run_demo", "headline_numbers",
           "attach_synthetic_truth", "format_result", "STAGES"]
