"""The report: every stage's figures gathered into one HTML file and one PDF.

:func:`build_report` reads the files the pipeline wrote (measurements,
calibration, and optionally the posterior, its chain, the synthetic truth,
a pose table, frames and the photos) and writes

* ``report.html``: self-contained, every figure an embedded base64 PNG
  (``embed=False`` links ``figures/*.png`` beside it instead);
* ``report.pdf``: the same figures, one a page (matplotlib ``PdfPages``);
* ``figures/*.png``: the figures themselves (small, palette-compressed).

Figures made here: photo overlays (detected vs fitted landmarks), reprojection
residuals, measured vs predicted angles per chord, parameter recovery against
the truth. The posterior (corner, traces, τ, predictive bands) and motion
(chord gallery, angles against time, E_f along a change) figures are the
stages' own functions (:mod:`vpcalib.posterior.plots`,
:mod:`vpcalib.motion.plots`), called, never redrawn here. A section whose
input is missing, or whose stage module is not there, is listed as
``stage not available: <reason>`` in both documents.

Every figure has a title, axes with units, and a one-line caption saying what
to look for.
"""
from __future__ import annotations

import base64
import html
import io
import os
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from vpcalib.calibration.document import calibration_from_document
from vpcalib.calibration.evaluate import measured_vs_true, parameter_recovery
from vpcalib.calibration.goodness import fit_summary, misfit_warning, worst_photo_lines
from vpcalib.core.chords import load_library, select
from vpcalib.core.errors import InputError
from vpcalib.core.hand import LANDMARK_NAMES, HandGeometry, angles_rad
from vpcalib.core.io import atomic_write_bytes, check_interrupt, output_lock, read_json, staging_dir
from vpcalib.core.table import build_table
from vpcalib.motion.animate import (
    MotionParams,
    Progression,
    animate_progression,
    check_frames,
    load_progression,
    paper_motion,
    poses_from_table,
    progression_from_json,
)
from vpcalib.motion.plots import angles_vs_time, chord_still_3d, energy_along_change
from vpcalib.photos.image_io import try_read_image
from vpcalib.photos.render_cv import BONES
from vpcalib.posterior.plots import corner_plot, predictive_bands, tau_plot, trace_plot
from vpcalib.sampling.chain import read_chain, tau_history

#: PNG resolution of the figures made here (dots per inch).
DPI = 80
#: At most this many photos are overlaid (6 a figure): all of a small folder in its order, else
#: the worst-fitting ones (reprojection RMS over the hand's size), worst first.
MAX_PHOTOS = 18
#: At most this many chords in the gallery.
MAX_GALLERY = 6
#: Chords of a voicing plan drawn in the report.
MAX_PLAN_STEPS = 12


@dataclass(frozen=True)
class ReportFigure:
    """One figure of the report: section, title, caption, PNG path."""

    section: str
    title: str
    caption: str
    png: str


@dataclass
class ReportResult:
    """What :func:`build_report` wrote."""

    html: Path
    pdf: Path
    figures: list = field(default_factory=list)       # ReportFigure
    skipped: list = field(default_factory=list)       # (section, reason)
    numbers: dict = field(default_factory=dict)       # headline numbers shown on top


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def compress_png(data: bytes, colors: int = 256) -> bytes:
    """Re-encode a PNG with an adaptive palette (a few times smaller, same look)."""
    from PIL import Image

    im = Image.open(io.BytesIO(data)).convert("RGB")
    q = im.quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    buf = io.BytesIO()
    q.save(buf, format="PNG", optimize=True)
    return buf.getvalue() if len(buf.getvalue()) < len(data) else data


class _Collector:
    """Saves figures into ``figures/`` and remembers them in order."""

    def __init__(self, folder: Path, say: Callable[[str], None]):
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.figures: list[ReportFigure] = []
        self.skipped: list[tuple] = []
        self.say = say

    def _name(self, stem: str) -> Path:
        return self.folder / f"{len(self.figures):02d}_{stem}.png"

    def add_fig(self, section: str, fig, title: str, caption: str, stem: str) -> None:
        """A matplotlib figure made here or by a stage (closed afterwards)."""

        plt = _plt()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
        plt.close(fig)
        path = self._name(stem)
        atomic_write_bytes(path, compress_png(buf.getvalue()))
        self.figures.append(ReportFigure(section, title, caption, str(path)))

    def add_png(self, section: str, png_path, title: str, caption: str) -> None:
        """A PNG a stage saved itself (re-compressed into figures/)."""

        data = Path(png_path).read_bytes()
        path = self._name(Path(png_path).stem)
        atomic_write_bytes(path, compress_png(data))
        if Path(png_path).resolve() != path.resolve():
            Path(png_path).unlink(missing_ok=True)
        self.figures.append(ReportFigure(section, title, caption, str(path)))

    def skip(self, section: str, reason: str) -> None:
        self.skipped.append((section, reason))
        self.say(f"    stage not available: {section}: {reason}")


# --------------------------------------------------------------------------- figures made here

def _hand_of(doc: dict):
    return HandGeometry.from_json(doc["hand"])


def photo_overlays(measurements: dict, photos_dir, max_photos: int = MAX_PHOTOS) -> list:
    """Figures (fig, title, caption) of photos with detected and fitted landmarks.

    Each panel is the photo cropped around the hand (axes in image pixels,
    OpenCV x right / y down): detected landmarks as open circles, the fitted
    model's reprojection as crosses joined by the hand skeleton. Where more than
    ``max_photos`` photos (views) are fitted, the ``max_photos`` with the largest
    reprojection RMS relative to the hand's box diagonal are shown, worst first: the
    ones a user needs to look at.
    """
    plt = _plt()
    ok = []
    for p in measurements["photos"]:
        if p.get("status") == "failed" or "landmarks_px" not in p:
            continue
        ok.append(p)
        # the other views of a shot (fitted jointly with the first)
        for v in (p.get("diagnostics") or {}).get("views") or []:
            if "landmarks_px" in v and "observed_px" in v:
                ok.append({"image": v["image"], "chord": p["chord"], "landmarks_px": v["landmarks_px"],
                           "observed_px": v["observed_px"],
                           "reproj_rms_px": v.get("reproj_rms_px", p["reproj_rms_px"])})
    n_all = len(ok)
    if n_all > max_photos:
        def badness(p):
            # a photo with no RMS or no extent sorts first: it is the one to look at
            fitted = np.asarray(p["landmarks_px"], float)
            size = float(np.linalg.norm(np.nanmax(fitted, axis=0) - np.nanmin(fitted, axis=0)))
            rms = p.get("reproj_rms_px")
            return np.inf if rms is None or not np.isfinite(size) else rms / max(size, 1e-9)

        ok = sorted(ok, key=badness, reverse=True)[:max_photos]
    out = []
    for start in range(0, len(ok), 6):
        chunk = ok[start:start + 6]
        cols = min(3, len(chunk))
        rows = (len(chunk) + cols - 1) // cols
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
        for ax in axes.ravel()[len(chunk):]:
            ax.axis("off")
        for ax, p in zip(axes.ravel(), chunk):
            fitted = np.asarray(p["landmarks_px"], float)
            obs = [o for o in p["observed_px"]]
            # a photo that cannot be read: the panel without it
            img = try_read_image(Path(photos_dir) / p["image"])[0] if photos_dir else None
            pts = np.vstack([fitted] + [np.asarray(o, float)[None] for o in obs if o is not None])
            lo, hi = pts.min(0) - 60, pts.max(0) + 60
            if img is not None:
                h, w = img.shape[:2]
                lo, hi = np.maximum(lo, 0), np.minimum(hi, [w, h])
                x0, y0, x1, y1 = (int(v) for v in (*lo, *hi))
                ax.imshow(img[y0:y1, x0:x1, ::-1], extent=(x0, x1, y1, y0))
            for i, j in BONES:
                ax.plot(fitted[[i, j], 0], fitted[[i, j], 1], "-", color="yellow", lw=0.9, alpha=0.8)
            ax.plot(fitted[:, 0], fitted[:, 1], "x", color="red", ms=5, mew=1.2, label="fitted model")
            o = np.array([v for v in obs if v is not None], float).reshape(-1, 2)
            ax.plot(o[:, 0], o[:, 1], "o", mfc="none", mec="cyan", ms=7, mew=1.2, label="detected")
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(hi[1], lo[1])
            ax.set_title(f"{p['image']} ({p['chord']}), RMS {p['reproj_rms_px']:.2f} px"
                         + ("" if img is not None else "\n(photo not found: --photos DIR)"), fontsize=8)
            ax.set_xlabel("x (px)", fontsize=7)
            ax.set_ylabel("y (px)", fontsize=7)
            ax.tick_params(labelsize=6)
        axes.ravel()[0].legend(fontsize=7, loc="upper right")
        which = (f"Photos {start + 1}-{start + len(chunk)}" if n_all <= max_photos else
                 f"Worst-fitting photos {start + 1}-{start + len(chunk)} of {n_all}")
        title = f"{which}: detected and fitted landmarks"
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        cap = ("Cyan circles: landmarks detected in the photo; red crosses and yellow skeleton: the fitted "
               "hand model reprojected. Look for crosses inside the circles; a lone circle is an outlier "
               "the fit down-weighted.")
        if n_all > max_photos:
            cap += (f" Shown: the {len(ok)} of {n_all} fitted photos with the largest reprojection RMS "
                    f"relative to the hand's size, worst first; the {n_all - len(ok)} others fit better.")
        out.append((fig, title, cap))
    return out


def reprojection_residuals(measurements: dict):
    """(fig, title, caption): histogram of landmark residuals and per-photo RMS."""

    plt = _plt()
    ok = [p for p in measurements["photos"] if p.get("status") != "failed" and "residuals_px" in p]
    if not ok:
        raise ValueError("no fitted photo")
    res = np.array([[np.nan if v is None else v for v in p["residuals_px"]] for p in ok], float)
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(13, 3.6))
    v = res[np.isfinite(res)]
    a1.hist(v, bins=30, color="tab:blue")
    a1.set_xlabel("landmark residual (px)")
    a1.set_ylabel("landmarks (count)")
    a1.set_title("All landmarks", fontsize=9)
    rms = [p["reproj_rms_px"] for p in ok]
    a2.bar(np.arange(len(ok)), rms, color="tab:green")
    a2.set_xticks(np.arange(len(ok)))
    # the photo's own name (several photos share a chord), then its chord
    a2.set_xticklabels([f"{Path(p['image']).stem} ({p['chord']})" if p.get("chord") else Path(p["image"]).stem
                        for p in ok], rotation=90, fontsize=6)
    a2.set_xlabel("photo (chord)")
    a2.set_ylabel("reprojection RMS (px)")
    a2.set_title("Per photo", fontsize=9)
    seen = np.isfinite(res).any(axis=0)      # a landmark never seen has no median
    med = np.zeros(21)
    med[seen] = np.nanmedian(res[:, seen], axis=0)
    a3.bar(np.arange(21), np.nan_to_num(med), color="tab:orange")
    a3.set_xticks(np.arange(21))
    a3.set_xticklabels(LANDMARK_NAMES, rotation=90, fontsize=6)
    a3.set_xlabel("landmark (MediaPipe order)")
    a3.set_ylabel("median residual (px)")
    a3.set_title("Per landmark", fontsize=9)
    title = "Reprojection residuals of the per-photo fits"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    # the noise each photo's fit assumed (measure writes it; markers ~1 px, a detector's scales
    # with the hand's size in the photo)
    sig = [p["sigma_px"] for p in ok if isinstance(p.get("sigma_px"), (int, float))]
    noise = f"the landmark noise the fits assumed (median {np.median(sig):.1f} px)" if sig else "the landmark noise"
    cap = (f"Distance between detected and fitted landmarks (median {np.median(v):.2f} px, "
           f"95th percentile {np.percentile(v, 95):.2f} px). Look for a narrow histogram near "
           f"{noise} and no photo or landmark far above the rest.")
    return fig, title, cap


def angles_measured_vs_predicted(calibration: dict):
    """(fig, title, caption): measured vs calibrated-minimum angles, fitted and held out."""

    plt = _plt()
    meas = calibration["measurements"]["document"]
    photos = meas["photos"]
    hand = _hand_of(calibration)
    by_image = {p["image"]: p for p in photos if "a" in p}
    groups = {"fitted": calibration.get("residuals", []),
              "held out": (calibration.get("holdout") or {}).get("photos", [])}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.4), gridspec_kw={"width_ratios": [1, 1.6]})
    per_chord = []
    allv = []
    for (label, rows), colour in zip(groups.items(), ("tab:blue", "tab:red")):
        xs, ys = [], []
        for r in rows:
            p = by_image.get(r["image"])
            if p is None or "a_pred" not in r:
                continue
            m = np.degrees(np.asarray(angles_rad(np.asarray(p["a"], float), hand))).ravel()
            q = np.degrees(np.asarray(angles_rad(np.asarray(r["a_pred"], float), hand))).ravel()
            xs.append(m)
            ys.append(q)
            per_chord.append((r["chord"], float(np.sqrt(np.mean((q - m) ** 2))), label))
        if xs:
            xs, ys = np.concatenate(xs), np.concatenate(ys)
            allv += [xs, ys]
            a1.plot(xs, ys, ".", color=colour, ms=4, alpha=0.7,
                    label=f"{label} ({len(rows)} photos, RMS {np.sqrt(np.mean((ys - xs) ** 2)):.2f} deg)")
    if not allv:
        plt.close(fig)
        raise ValueError("no residuals in the calibration")
    lim = [float(min(v.min() for v in allv)) - 5, float(max(v.max() for v in allv)) + 5]
    a1.plot(lim, lim, "k-", lw=0.8)
    a1.set_xlim(lim)
    a1.set_ylim(lim)
    a1.set_xlabel("measured joint angle (deg)")
    a1.set_ylabel("predicted by the calibrated model (deg)")
    a1.legend(fontsize=7, loc="upper left")
    a1.set_title("Every DOF of every photo", fontsize=9)
    x = np.arange(len(per_chord))
    a2.bar(x, [r for _, r, _ in per_chord], color=["tab:blue" if g == "fitted" else "tab:red"
                                                    for _, _, g in per_chord])
    a2.set_xticks(x)
    a2.set_xticklabels([c for c, _, _ in per_chord], rotation=90, fontsize=7)
    a2.set_xlabel("chord (blue fitted, red held out)")
    a2.set_ylabel("angle RMS, predicted - measured (deg)")
    a2.set_title("Per chord", fontsize=9)
    title = "Measured vs predicted joint angles per chord"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    cap = ("Predicted = the energy minimum under the calibrated parameters. Points on the diagonal are "
           "reproduced; held-out chords (red) were not fitted, so their error is the honest test.")
    return fig, title, cap


def voicing_plan_figure(plan: dict):
    """The progression's chosen positions as fretboard diagrams, over the cost of
    every candidate of each chord (chosen one filled).

    Parameters
    ----------
    plan : dict
        A voicing plan (data_schema/voicing_plan.schema.json, ``vpcalib voicing``).

    Returns
    -------
    (fig, title, caption)
    """
    plt = _plt()
    steps = plan["steps"][:MAX_PLAN_STEPS]
    cands = {c["chord"]: [k for k in c["candidates"] if k.get("status") == "ok"] for c in plan["chords"]}
    n = len(steps)
    fig, axes = plt.subplots(2, n, figsize=(max(4.0, 1.6 * n), 4.6), squeeze=False,
                             gridspec_kw={"height_ratios": [2.2, 1.0]})
    for j, st in enumerate(steps):
        ax = axes[0, j]
        frets = [f for f in st["frets"] if f > 0]
        # from the nut unless the shape sits higher up the neck
        lo = 1 if not frets or max(frets) <= 4 else min(frets)
        n_rows = max(4, (max(frets) - lo + 1) if frets else 4)
        for s in range(6):
            ax.plot([s, s], [0, n_rows], color="0.35", lw=0.8)
        for r in range(n_rows + 1):
            ax.plot([0, 5], [r, r], color="0.35", lw=2.0 if (r == 0 and lo == 1) else 0.8)
        for s, (f, fg) in enumerate(zip(st["frets"], st["fingers"])):
            if f > 0:
                y = f - lo + 0.5
                ax.scatter([s], [y], s=150, color="C0", zorder=3)
                if fg:
                    ax.text(s, y, str(fg), ha="center", va="center", color="white", fontsize=7, zorder=4)
            else:
                ax.text(s, -0.45, "x" if f < 0 else "o", ha="center", va="center", fontsize=8)
        ax.set_xlim(-0.7, 5.7)
        ax.set_ylim(n_rows + 0.2, -0.9)
        ax.axis("off")
        ax.set_title(f"{st['chord']}\n{st['position']}" + (f" (fret {lo})" if lo > 1 else ""), fontsize=8)
        bx = axes[1, j]
        cs = cands.get(st["chord"], [])
        ids = [c["id"] for c in cs]
        costs = [float(c["shape_cost"]) for c in cs]
        colors = ["C0" if i == st["position"] else "0.75" for i in ids]
        bx.bar(range(len(ids)), costs, color=colors)
        bx.set_xticks(range(len(ids)))
        bx.set_xticklabels(ids, rotation=90, fontsize=6)
        bx.tick_params(axis="y", labelsize=6)
        if j == 0:
            bx.set_ylabel("shape cost", fontsize=7)
    fig.tight_layout()
    title = "Voicing plan: the chosen position of each chord"
    cap = (f"Top: the position the plan chooses for each chord of the progression "
           f"({len(plan['steps'])} chords, total cost {float(plan['total_cost']):.1f}: shape "
           f"{float(plan['shape_cost']):.1f} + change {float(plan['change_cost']):.1f}); dots are the "
           f"fretted strings with the finger number, x a muted and o an open string. Bottom: the shape "
           f"cost of every reachable candidate of that chord (chosen in blue); the plan also weighs the "
           f"changes between consecutive shapes (docs/voicing.md).")
    if len(plan["steps"]) > MAX_PLAN_STEPS:
        cap += f" First {MAX_PLAN_STEPS} chords shown."
    return fig, title, cap


def parameter_recovery_figure(rec: dict):
    """(fig, title, caption): calibrated θ minus true θ, with 2 SE and posterior 95 % bars."""
    plt = _plt()
    names = rec["names"]
    d = rec["theta"] - rec["truth"]
    se = rec["se"]
    det = rec["determined"]
    P = len(names)
    fig, ax = plt.subplots(figsize=(max(8, 0.28 * P + 2), 4.6))
    x = np.arange(P)
    scale = np.where(np.isfinite(se) & (se > 0), se, np.nan)
    ax.axhline(0, color="k", lw=0.8)
    ax.errorbar(x[det], (d / scale)[det], yerr=2, fmt="o", color="tab:blue", ms=4, capsize=2,
                label="calibration, determined (bar: 2 SE)")
    if (~det).any():
        ax.errorbar(x[~det], (d / scale)[~det], yerr=2, fmt="o", color="0.6", ms=4, capsize=2,
                    label="calibration, set mostly by the prior")
    if "q025" in rec:
        ax.plot(x, (rec["q025"] - rec["truth"]) / scale, "_", color="tab:red", ms=8, mew=1.5,
                label="posterior 2.5 / 97.5 % (minus truth)")
        ax.plot(x, (rec["q975"] - rec["truth"]) / scale, "_", color="tab:red", ms=8, mew=1.5)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=90, fontsize=6)
    ax.set_xlabel("parameter θ (a0: normalised angle; log_*: ln weight factor; palm_offset: mm / rad)")
    ax.set_ylabel("(estimate - truth) / SE (standard errors)")
    ax.set_ylim(-8, 8)
    ax.legend(fontsize=7, loc="upper right")
    w2 = rec.get("within_2se")
    a0 = rec.get("a0_rms_deg")
    title = "Parameter recovery against the synthetic truth"
    ax.set_title(title + (f": a0 RMS {a0:.2f} deg" if a0 is not None else ""), fontsize=10)
    fig.tight_layout()
    cap = ("Each parameter's error in units of its standard error; most blue points should lie within "
           f"+-2 (here {100 * w2:.0f} % of the determined ones)." if w2 is not None else
           "Each parameter's error in units of its standard error; most should lie within +-2.")
    return fig, title, cap


# --------------------------------------------------------------------------- sections

def _try(col: _Collector, section: str, fn: Callable[[], None]) -> None:
    try:
        fn()
    except (ModuleNotFoundError, ImportError) as e:
        col.skip(section, f"module missing ({e})")
    except ValueError as e:  # vpcalib's own refusals (InputError too) say what is missing
        col.skip(section, str(e))
    except (KeyError, FileNotFoundError) as e:
        col.skip(section, f"{type(e).__name__}: {e}")


def build_report(out_dir, *, measurements=None, calibration=None, posterior=None, chain=None, truth=None,
                 table=None, frames=None, photos=None, progression: str | None = None, embed: bool = True,
                 title: str = "vpcalib report", progress: Callable | None = None,
                 plan=None) -> ReportResult:
    """Write report.html, report.pdf and figures/ into ``out_dir``.

    Parameters
    ----------
    measurements, calibration : path, optional
        ``measurements.json`` and ``calibration.json`` (the calibration
        embeds its measurements, so either gives the measurement figures).
    posterior : path, optional       posterior summary (``vpcalib summarize``)
    chain : path, optional           the chain (.h5) for the trace and τ plots
    truth : path, optional           a synthetic set's ``truth.json``: parameter recovery
    table : path, optional           pose table; default: solved at the calibrated θ
    frames : path, optional          frames.json: its progression is animated again for the plots
    photos : path, optional          folder of the photos (default: beside the measurements,
                                     or the truth file's folder)
    progression : str, optional      when no frames are given (default: the first chords of the table);
                                     parsed and checked (a chord under one frame at MOTION_FPS, or not
                                     in --table) before anything is drawn
    embed : bool                     base64 images in the HTML (else links to figures/)
    plan : path, optional            a voicing plan (``vpcalib voicing``): its section is added
    """

    say = progress or (lambda m: None)
    out = Path(out_dir)
    # Every input given is read (and refused if bad) before anything is
    # drawn or written: a bad one is an InputError, never a section marked
    # 'not available' in a report that looks complete.
    meas = read_json(measurements, "measurements") if measurements else None
    cal = read_json(calibration, "calibration") if calibration else None
    if meas is None and cal is not None:
        meas = cal["measurements"]["document"]
    post = read_json(posterior, "posterior_summary") if posterior else None
    tru = read_json(truth, "synth_truth") if truth else None
    table_doc = read_json(table, "pose_table") if table else None
    if frames:
        read_json(frames, "frames")
    plan_doc = read_json(plan, "voicing_plan") if plan is not None else None
    chain_data = read_chain(chain) if chain else None
    if photos is not None and not Path(photos).is_dir():
        raise InputError("not a folder of photos", path=str(photos), fix="give the folder that holds the photos")
    prog = None
    if progression and not frames:
        # the progression given is the one animated, parsed once here: a chord under one frame at
        # the report's frame rate or not in the table is bad input (as for `vpcalib animate`)
        prog = load_progression(progression)
        check_frames(prog, MOTION_FPS)
        if table_doc is not None:
            poses_from_table(table_doc, prog.chords, path=str(table))
    # Built in a temporary sibling folder and published by rename at the end:
    # an older report stays whole until the new one is complete. A second report into the same
    # folder meanwhile is refused (core.io.output_lock), not built and published over this one.
    with output_lock(out, "this report"):
        tmp = staging_dir(out, "report")
        try:
            res = _build(tmp, say, meas=meas, cal=cal, post=post, tru=tru, table_doc=table_doc,
                         chain_data=chain_data, frames=frames, photos=photos, measurements=measurements,
                         truth=truth, progression=prog, embed=embed, title=title, plan_doc=plan_doc)
            publish_folder(tmp, out, REPORT_ENTRIES)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return _moved(res, tmp, out)


#: What a report folder holds; a folder holding only these is replaced as a whole.
REPORT_ENTRIES = ("report.html", "report.pdf", "figures")


def publish_folder(tmp: Path, out: Path, entries: tuple) -> None:
    """Publish the finished folder ``tmp`` as ``out`` by renames.

    A missing ``out``, or one that holds only ``entries``, is replaced as a
    whole (rename aside, rename in, remove the old one). A folder that also
    holds other files keeps them: each entry is swapped in by rename.
    """
    check_interrupt()
    if not out.exists():
        os.rename(tmp, out)
        return
    if not out.is_dir():
        raise InputError("is a file, not a folder", path=str(out), fix="give a folder for the report")
    old = staging_dir(out, "old")
    os.rmdir(old)
    if {p.name for p in out.iterdir()} <= set(entries):
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
        return
    old.mkdir()
    for name in entries:
        src, dst = tmp / name, out / name
        if dst.is_dir():
            os.rename(dst, old / name)
        if src.exists():
            os.replace(src, dst)
    shutil.rmtree(old, ignore_errors=True)
    shutil.rmtree(tmp, ignore_errors=True)


def _moved(res: "ReportResult", tmp: Path, out: Path) -> "ReportResult":
    def mv(p):
        return str(out / Path(p).relative_to(tmp))

    figs = [replace(f, png=mv(f.png)) for f in res.figures]
    return ReportResult(out / res.html.name, out / res.pdf.name, figs, res.skipped, res.numbers)


def _build(out: Path, say, *, meas, cal, post, tru, table_doc, chain_data, frames, photos, measurements, truth,
           progression, embed, title, plan_doc) -> "ReportResult":
    col = _Collector(out / "figures", say)
    if photos is None and meas is not None and measurements and meas.get("photos_dir"):
        photos = Path(measurements).parent / meas["photos_dir"]        # as `vpcalib measure` recorded it
    if photos is None:
        photos = Path(truth).parent if truth else (Path(measurements).parent if measurements else None)
    if meas is not None and meas.get("photos"):
        lost = [p["image"] for p in meas["photos"] if not (photos and (Path(photos) / p["image"]).is_file())]
        if lost:
            say(f"    {len(lost)} of {len(meas['photos'])} photos not found in {photos or 'any folder'}: their "
                f"overlays show the points alone (give --photos DIR)")
    numbers: dict = {}

    # 1. measurement
    sec = "Measurement: photos and landmark fits"
    if meas is None:
        col.skip(sec, "no measurements (--measurements)")
    else:
        def s1():
            figs = photo_overlays(meas, photos)
            if not figs:
                raise ValueError("no fitted photo in the measurements")
            for k, (fig, t, c) in enumerate(figs):
                col.add_fig(sec, fig, t, c, f"photos_{k}")
            col.add_fig(sec, *reprojection_residuals(meas), "reprojection")
        _try(col, sec, s1)
        if tru is not None:
            cmp = measured_vs_true(meas, tru)
            numbers["measured vs true angle RMS, DOFs in view (deg)"] = cmp["rms_deg_seen"]
            numbers["measured vs true angle RMS, all DOFs (deg)"] = cmp["rms_deg"]
        ok = [p for p in meas["photos"] if p.get("status") != "failed"]
        numbers["photos fitted"] = f"{len(ok)} of {len(meas['photos'])}"
        # measurements made without photos (cal.synthetic_measurements) have no reprojection
        rep = [p["reproj_rms_px"] for p in ok if "reproj_rms_px" in p]
        if rep:
            numbers["median reprojection RMS (px)"] = float(np.median(rep))
        if meas.get("camera", {}).get("rms_px") is not None:
            numbers["camera RMS (px)"] = meas["camera"]["rms_px"]

    # 2. calibration
    sec = "Calibration: measured vs predicted angles"
    rec = None
    if cal is None:
        col.skip(sec, "no calibration (--calibration)")
    else:
        _try(col, sec, lambda: col.add_fig(sec, *angles_measured_vs_predicted(cal), "angles"))
        numbers.update(goodness_numbers(cal))
        sm = (cal.get("holdout") or {}).get("summary") or {}
        for k, lab in (("rms_deg_vs_measured", "held-out angle RMS vs measured (deg)"),
                       ("rms_deg_vs_truth", "held-out angle RMS vs true (deg)"),
                       ("rms_deg_vs_measured_reference", "held-out RMS, paper preset (deg)")):
            if sm.get(k) is not None:
                numbers[lab] = sm[k]
        sec = "Parameter recovery against the truth"
        if tru is None:
            col.skip(sec, "no synthetic truth (--truth); a real player's θ is unknown")
        else:
            def s2():
                nonlocal rec

                rec = parameter_recovery(cal, tru["player"], post)
                col.add_fig(sec, *parameter_recovery_figure(rec), "recovery")
                if rec["a0_rms_deg"] is not None:
                    numbers["a0 recovery RMS (deg)"] = rec["a0_rms_deg"]
                if rec.get("coverage_95") is not None:
                    numbers["posterior 95 % coverage of the truth"] = f"{100 * rec['coverage_95']:.0f} %"
            _try(col, sec, s2)

    # 3. posterior
    sec = "Posterior: corner plot, traces, convergence"
    if post is None:
        col.skip(sec, "no posterior summary (--posterior)")
    else:
        def s3():
            truths = rec["truth"] if rec is not None else None
            import logging

            # corner logs a warning per panel when a short chain gives too few
            # points for contours; the figure itself says enough.
            prev = logging.root.level
            logging.root.setLevel(logging.ERROR)
            try:
                f = corner_plot(np.asarray(post["draws"]), post["names"], col.folder / "corner.png",
                                truths=truths)
            finally:
                logging.root.setLevel(prev)
            col.add_png(sec, f.path, "Posterior corner plot", f.caption)
            if chain_data is not None:
                ch, _ = chain_data
                f = trace_plot(ch, post["names"], col.folder / "traces.png", discard=post["chain"]["discard"])
                col.add_png(sec, f.path, "Walker traces", f.caption)
                lengths, taus = tau_history(ch)
                if len(lengths):
                    f = tau_plot(lengths, taus, post["names"], col.folder / "tau.png",
                                 tau_factor=post["convergence"]["tau_factor"])
                    col.add_png(sec, f.path, "Autocorrelation time vs chain length", f.caption)
            else:
                col.skip("Walker traces", "no chain file (--chain)")
        _try(col, sec, s3)
        c = post["convergence"]
        numbers["posterior"] = c["message"]
        if post.get("warnings"):
            # the chain disagrees with calibrate's Laplace report: say where, on top
            numbers["posterior disagrees with calibrate"] = " | ".join(post["warnings"])

    # 4. pose table, gallery, motion
    sec = "Chord gallery: each chord's hand shape (3D)"
    tab = None
    try:
        tab = table_doc if table_doc is not None else _table(None, cal)
    except (ValueError, KeyError, ImportError) as e:
        col.skip(sec, f"no pose table: {e}")
    if tab is None and table_doc is None and cal is None:
        col.skip(sec, "no pose table (--table) and no calibration to solve one")
    if tab is None:
        col.skip("Transitions: angles against time, E_f along the path", "no pose table to animate")
    if tab is not None:
        def s4():
            ids = [e["id"] for e in tab["positions"] if e["status"] == "ok"][:MAX_GALLERY]
            if not ids:
                raise ValueError(f"none of the table's {len(tab['positions'])} positions is ok (each is "
                                 f"unreachable or invalid: `vpcalib table`'s summary says why)")
            for cid in ids:
                m = chord_still_3d(tab, cid)
                col.add_fig(sec, m.fig, m.title, m.caption, f"chord_{cid}")
            if "posterior" in tab and any("angles_rad_q05" in e for e in tab["positions"]):
                truth_a = None
                if tru is not None:
                    h = HandGeometry.from_json(tab["hand"])
                    truth_a = {p["chord"]: np.asarray(angles_rad(np.asarray(p["a"]), h)) for p in tru["photos"]}
                f = predictive_bands(tab, col.folder / "predictive_bands.png", truth_a=truth_a)
                col.add_png(sec, f.path, "Posterior-predictive joint angles", f.caption)
        _try(col, sec, s4)
        sec = "Transitions: angles against time, E_f along the path"
        _try(col, sec, lambda: _motion_section(col, sec, tab, frames, progression))
    if plan_doc is not None:
        sec = "Voicing plan"
        _try(col, sec, lambda: col.add_fig(sec, *voicing_plan_figure(plan_doc), "voicing_plan"))
    html_path, pdf_path = write_documents(out, title, col.figures, col.skipped, numbers, embed=embed)
    return ReportResult(html_path, pdf_path, col.figures, col.skipped, numbers)


def goodness_numbers(calibration: dict) -> dict:
    """The report's headline lines on a calibration's goodness of fit: its verdict and, for a
    misfit, the warning and the worst photos (never 'ok' about a misfit); and calibrate's warnings."""
    fq = calibration.get("fit_quality")
    out = {"calibration goodness of fit": fit_summary(fq) if fq else
           "not computed (file written before vpcalib stored it)"}
    misfit = misfit_warning(fq)
    if misfit:
        out["WARNING: calibration"] = misfit
        out["worst-fitting photos"] = "; ".join(ln.strip() for ln in worst_photo_lines(fq))
    # calibrate's own warnings (chords the tuned model does not press, parameters at a bound,
    # photos skipped): what it printed, kept in the file
    rest = [w for w in calibration.get("warnings", []) if w != misfit]      # the misfit's line is above
    if rest:
        out["calibrate's warnings"] = " | ".join(rest)
    return out


def _table(table, cal):
    if table:
        return read_json(table, "pose_table")
    if cal is None:
        return None

    chords = list(dict.fromkeys(r["chord"] for r in cal["residuals"]))
    src = cal["measurements"]["document"].get("chords_source", "builtin")
    lib = select(load_library(src), chords)
    calib = calibration_from_document(cal)
    return build_table(lib, calib.params, calib.hand, source=src, params_source="calibration")


#: Frame rate of the report's motion figures when no --frames are given.
MOTION_FPS = 15.0


def _motion_section(col: _Collector, sec: str, tab: dict, frames, progression: Progression | None) -> None:
    fps = MOTION_FPS
    motion = paper_motion()
    if frames:
        fr = read_json(frames, "frames")
        prog = progression_from_json({"format": "vpcalib.progression", "version": 1,
                                      "chords": fr["progression"]}, path=str(frames))
        fps = float(fr["fps"])
        motion = MotionParams.from_json(fr["motion"], path=str(frames))
    else:
        ok = [e["id"] for e in tab["positions"] if e["status"] == "ok"]
        if len(ok) < 2:
            raise ValueError("fewer than 2 solvable chords to animate")
        prog = progression or load_progression(" ".join(f"{c}:1" for c in ok[:3]))
    fr_obj, _, _ = animate_progression(tab, prog, fps, motion)
    m = angles_vs_time(fr_obj, prog, HandGeometry.from_json(tab["hand"]))
    col.add_fig(sec, m.fig, m.title, m.caption, "angles_vs_time")
    chords = prog.chords
    for c0, c1 in list(zip(chords[:-1], chords[1:]))[:2]:
        m = energy_along_change(tab, c0, c1, motion)
        col.add_fig(sec, m.fig, m.title, m.caption, f"energy_{c0}_{c1}")


# --------------------------------------------------------------------------- documents

_CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{border-bottom:2px solid #333}h2{margin-top:2em;border-bottom:1px solid #aaa}
figure{margin:1.5em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:0.9em;color:#444;margin-top:0.3em}.skip{color:#a00}
table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"""


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_documents(out: Path, title: str, figures: list, skipped: list, numbers: dict, *,
                    embed: bool = True) -> tuple[Path, Path]:
    """report.html (figures embedded as base64, or linked) and report.pdf."""

    out.mkdir(parents=True, exist_ok=True)
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    if numbers:
        parts.append("<h2>Headline numbers</h2><table>")
        for k, v in numbers.items():
            parts.append(f"<tr><th>{html.escape(k)}</th><td>{html.escape(_fmt(v))}</td></tr>")
        parts.append("</table>")
    if skipped:
        parts.append("<h2>Sections not shown</h2><ul>")
        for s, r in skipped:
            parts.append(f"<li class='skip'>stage not available: {html.escape(s)}: {html.escape(r)}</li>")
        parts.append("</ul>")
    section = None
    for f in figures:
        if f.section != section:
            section = f.section
            parts.append(f"<h2>{html.escape(section)}</h2>")
        if embed:
            src = "data:image/png;base64," + base64.b64encode(Path(f.png).read_bytes()).decode()
        else:
            src = os.path.relpath(f.png, out).replace(os.sep, "/")
        parts.append(f"<figure><img src='{src}' alt='{html.escape(f.title)}'>"
                     f"<figcaption><b>{html.escape(f.title)}.</b> {html.escape(f.caption)}</figcaption></figure>")
    parts.append("</body></html>\n")
    html_path = out / "report.html"
    atomic_write_bytes(html_path, "\n".join(parts).encode())
    pdf_path = out / "report.pdf"
    atomic_write_bytes(pdf_path, _pdf_bytes(title, figures, skipped, numbers))
    return html_path, pdf_path


def _pdf_bytes(title: str, figures: list, skipped: list, numbers: dict) -> bytes:
    import textwrap

    from matplotlib.backends.backend_pdf import PdfPages

    plt = _plt()
    buf = io.BytesIO()
    with PdfPages(buf) as pdf:
        fig = plt.figure(figsize=(8.27, 11.69))
        lines = [title, ""] + [f"{k}: {_fmt(v)}" for k, v in numbers.items()]
        if skipped:
            lines += ["", "Sections not shown:"] + [f"stage not available: {s}: {r}" for s, r in skipped]
        wrapped = []
        for ln in lines:
            wrapped += textwrap.wrap(ln, 95) or [""]
        fig.text(0.06, 0.95, "\n".join(wrapped), va="top", fontsize=9, family="monospace")
        pdf.savefig(fig)
        plt.close(fig)
        for f in figures:
            # uint8 RGB: matplotlib would otherwise embed the float RGBA array
            from PIL import Image

            img = np.asarray(Image.open(f.png).convert("RGB"))
            fig = plt.figure(figsize=(8.27, 11.69))
            ax = fig.add_axes((0.05, 0.12, 0.9, 0.8))
            ax.imshow(img, interpolation="none")
            ax.axis("off")
            fig.text(0.5, 0.95, f"{f.section}\n{f.title}", ha="center", va="top", fontsize=10)
            fig.text(0.06, 0.1, "\n".join(textwrap.wrap(f.caption, 110)), va="top", fontsize=8)
            pdf.savefig(fig)
            plt.close(fig)
    return buf.getvalue()


__all__ = ["ReportFigure", "ReportResult", "build_report", "photo_overlays", "reprojection_residuals",
           "angles_measured_vs_predicted", "parameter_recovery_figure", "goodness_numbers", "voicing_plan_figure", "write_documents", "compress_png"]
