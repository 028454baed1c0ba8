"""matplotlib previews of chord shapes and motion (for users and the report).

Every figure function returns a :class:`MotionFigure` (the figure, its title
and a caption string for the report); :func:`save_animation` writes a GIF
(Pillow) or MP4 (frames drawn by matplotlib, encoded by OpenCV, since no
ffmpeg binary is assumed). Units: mm in the neck frame (DESIGN §4), angles in
degrees, time in seconds.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vpcalib.core._jax import jax, jnp
from vpcalib.core.energy import energy_f
from vpcalib.core.hand import DOF_NAMES, FINGER_NAMES, HandGeometry, angles_rad  # noqa: E402
from vpcalib.core.io import atomic_write_bytes, check_interrupt
from vpcalib.core.neck import N_STRINGS, NeckGeometry  # noqa: E402
from vpcalib.motion.animate import evaluate, paper_motion, poses_from_table, straight_line, transition
from vpcalib.photos.render_cv import (
    BONES,  # noqa: E402
    write_video,
)

FINGER_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple")


class MotionFigure(NamedTuple):
    """A figure with its title and a caption (one paragraph, for the report)."""

    fig: object
    title: str
    caption: str

    def save(self, path: str | os.PathLike, dpi: int = 110) -> Path:
        """Save atomically (PNG/PDF/SVG by extension) and return the path."""
        import io

        buf = io.BytesIO()
        fmt = Path(path).suffix.lstrip(".") or "png"
        self.fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight")
        atomic_write_bytes(path, buf.getvalue())
        return Path(path)


def _bone_finger(i: int, j: int) -> int:
    """Finger whose colour a bone gets: that of its distal landmark; -1 (grey)
    for the palm rays and knuckle line, which belong to no finger."""
    if (i, j) != (0, 1) and j in (5, 9, 13, 17):
        return -1
    return (j - 1) // 4


def _draw_neck(ax, neck: NeckGeometry, n_frets: int):
    x_end = float(neck.fret_x(n_frets)) + 10.0
    xs = np.linspace(-5.0, x_end, 12)
    hw = neck.half_width(xs)
    z = -3.0
    ax.plot(np.r_[xs, xs[::-1], xs[:1]], np.r_[-hw, hw[::-1], -hw[:1]], np.full(2 * len(xs) + 1, z),
            color="saddlebrown", lw=1.2)
    for n in range(0, n_frets + 1):
        x = float(neck.fret_x(n))
        h = float(neck.half_width(x))
        ax.plot([x, x], [-h, h], [z, z], color="0.5" if n else "0.1", lw=2.0 if n == 0 else 0.8)
    for s in range(N_STRINGS):
        ax.plot([0.0, x_end], [neck.string_y(s, 0.0), neck.string_y(s, x_end)], [0.0, 0.0],
                color="0.3", lw=0.6)


def _skeleton_lines(ax, lm, alpha=1.0):
    lines = []
    for i, j in BONES:
        f = _bone_finger(i, j)
        c = "0.35" if f < 0 else FINGER_COLOURS[f]
        (ln,) = ax.plot(*lm[[i, j]].T, color=c, lw=2.2, alpha=alpha)
        lines.append(ln)
    pts = ax.scatter(*lm.T, s=8, color="k", depthshade=False)
    return lines, pts


def _equal_3d(ax, pts):
    lo, hi = pts.min(0), pts.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo).max() * 1.05
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x along neck (mm)")
    ax.set_ylabel("y across (mm)")
    ax.set_zlabel("z out of board (mm)")


def _n_frets_for(lm, neck):
    return int(np.clip(np.searchsorted(neck.fret_x(np.arange(neck.n_frets + 1)), lm[..., 0].max()) + 1,
                       4, neck.n_frets))


def chord_still_3d(table: dict, chord: str, neck: NeckGeometry | None = None,
                   elev: float = 35.0, azim: float = -60.0) -> MotionFigure:
    """3D skeleton of one chord shape of a pose table, over the fretboard."""

    poses_from_table(table, [chord])  # clear error if missing
    e = next(p for p in table["positions"] if p["id"] == chord)
    neck = NeckGeometry.from_json(table["neck"]) if neck is None and "neck" in table else (neck or NeckGeometry())
    lm = np.asarray(e["landmarks_mm"], dtype=float)
    fig = plt.figure(figsize=(6.4, 5.4))
    ax = fig.add_subplot(projection="3d")
    n_frets = _n_frets_for(lm, neck)
    _draw_neck(ax, neck, n_frets)
    _skeleton_lines(ax, lm)
    targets = [neck.target(6 - p["string"], p["fret"]) for p in e.get("pressed", [])]
    if targets:
        ax.scatter(*np.array(targets).T, marker="x", s=40, color="k", depthshade=False, label="string target")
        ax.legend(loc="upper left", fontsize=8)
    board = np.array([[0, -neck.half_width(0), 0], [neck.fret_x(n_frets), neck.half_width(neck.fret_x(n_frets)), 0]])
    _equal_3d(ax, np.concatenate([lm, board]))
    ax.view_init(elev=elev, azim=azim)
    title = f"Chord shape {chord}: hand skeleton on the fretboard"
    ax.set_title(title, fontsize=10)
    worst = max(e["tip_error_mm"].values()) if e.get("tip_error_mm") else 0.0
    caption = (f"Energy minimum of chord {chord} ({e['status']}): the 21 landmarks (neck frame, mm; "
               f"thumb red, index blue, middle green, ring orange, little purple) over frets 0-{n_frets} and "
               f"the six strings; x marks the pressed string targets. E_f = {e['energy_f']:.2f}, "
               f"worst fingertip error {worst:.2f} mm.")
    return MotionFigure(fig, title, caption)


def angles_vs_time(frames, progression, hand: HandGeometry, show_energy: bool = True) -> MotionFigure:
    """Joint angles (degrees) of every finger against time, chord changes shaded.

    ``frames`` is a :class:`vpcalib.motion.animate.Frames` of ``progression``.
    """
    t = np.asarray(frames.t_s)
    deg = np.degrees(np.asarray(angles_rad(np.asarray(frames.a), hand)))   # (n, 5, 4)
    n_ax = 5 + (show_energy and frames.energy_f is not None)
    fig, axes = plt.subplots(n_ax, 1, figsize=(7.5, 1.5 * n_ax + 0.6), sharex=True)
    items = progression.items
    starts = np.concatenate([[0.0], np.cumsum([i.duration_s for i in items])])
    for ax in axes:
        for k, it in enumerate(items[:-1]):
            ax.axvspan(starts[k + 1] - it.change_s, starts[k + 1], color="0.85", lw=0)
        for s in starts[1:-1]:
            ax.axvline(s, color="0.4", ls="--", lw=0.8)
    for i in range(5):
        ax = axes[i]
        for j in range(4):
            ax.plot(t, deg[:, i, j], lw=1.3, label=DOF_NAMES[i][j])
        ax.set_ylabel(f"{FINGER_NAMES[i]}\n(deg)", fontsize=8)
        ax.legend(fontsize=6, ncol=4, loc="upper right")
    if n_ax == 6:
        axes[5].plot(t, np.asarray(frames.energy_f), color="k", lw=1.3)
        axes[5].set_ylabel("E_f\n(dimensionless)", fontsize=8)
    for k, it in enumerate(items):
        axes[0].text(0.5 * (starts[k] + starts[k + 1]), 1.02, it.chord, transform=axes[0].get_xaxis_transform(),
                     ha="center", va="bottom", fontsize=9, weight="bold")
    axes[-1].set_xlabel("time (s)")
    title = "Joint angles along the progression " + " ".join(f"{i.chord}:{i.duration_s:g}" for i in items)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    caption = ("Joint angles (degrees) of each finger against time (s) for the animated progression; grey bands "
               "are the chord changes (Hermite spline of paper eqs. 4-6), dashed lines the chord onsets, where "
               "the hand reaches the next chord shape." + (" Bottom: the finger energy E_f; it dips during a "
               "change as the hand relaxes and opens on the way (the -phi0 grad E_f term)." if n_ax == 6 else ""))
    return MotionFigure(fig, title, caption)


def energy_along_change(table: dict, chord0: str, chord1: str, motion=None, n: int = 201) -> MotionFigure:
    """E_f against t for one chord change: the animator's path (given preset,
    default the paper's), the same with phi0 = 0, and the straight line."""
    from dataclasses import replace

    motion = paper_motion() if motion is None else motion
    p = poses_from_table(table, [chord0, chord1])
    u = np.linspace(0.0, 1.0, n)
    ef = jax.jit(jax.vmap(energy_f, in_axes=(0, None)))
    tr_jit = jax.jit(transition, static_argnums=(6,))
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    curves = {}
    for label, m in ((f"Hermite, phi0 = {motion.phi0:g}", motion),
                     ("Hermite, phi0 = 0", replace(motion, phi0=0.0, phi1=0.0))):
        tr = tr_jit(p.a[0], p.a[1], p.palm[0], p.palm[1], p.params, m, True)
        curves[label] = np.asarray(ef(evaluate(tr.coef_a, u), p.params))
    curves["straight line"] = np.asarray(ef(straight_line(jnp.asarray(u), p.a[0], p.a[1]), p.params))
    for (label, y), ls in zip(curves.items(), ("-", "--", ":")):
        ax.plot(u, y, ls, lw=1.6, label=label)
    ax.set_xlabel("t (fraction of the change)")
    ax.set_ylabel("E_f (dimensionless)")
    ax.legend(fontsize=8)
    title = f"Finger energy along the change {chord0} -> {chord1}"
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    lo = {k: float(v.min()) for k, v in curves.items()}
    first = next(iter(lo))
    caption = (f"E_f (paper eq. 1) along the change {chord0} -> {chord1}: with the -phi0 grad E_f term the hand "
               f"passes through shapes of E_f down to {lo[first]:.2f}, below the straight-line minimum "
               f"{lo['straight line']:.2f} (the hand relaxes and opens on the way, paper fig. 4); without it "
               f"(phi0 = 0) the path is the straight segment, re-timed, minimum {lo['Hermite, phi0 = 0']:.2f}.")
    return MotionFigure(fig, title, caption)


def _animation_figure(lm_all, neck, elev, azim):
    fig = plt.figure(figsize=(5.6, 4.6))
    ax = fig.add_subplot(projection="3d")
    n_frets = _n_frets_for(lm_all, neck)
    _draw_neck(ax, neck, n_frets)
    lines, pts = _skeleton_lines(ax, lm_all[0])
    board = np.array([[0, -neck.half_width(0), 0], [neck.fret_x(n_frets), neck.half_width(neck.fret_x(n_frets)), 0]])
    _equal_3d(ax, np.concatenate([lm_all.reshape(-1, 3), board]))
    ax.view_init(elev=elev, azim=azim)
    title = ax.set_title("", fontsize=9)
    return fig, ax, lines, pts, title


def save_animation(frames, progression, path: str | os.PathLike, neck: NeckGeometry | None = None,
                   fps: float | None = None, stride: int = 1, elev: float = 35.0, azim: float = -60.0) -> Path:
    """Save the skeleton animation of ``frames`` as GIF or MP4 (by extension), atomically.

    ``stride`` keeps every stride-th frame (the playback rate is divided by it).
    Returns the path.
    """
    neck = neck or NeckGeometry()
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"animation must be .gif or .mp4, got {path.name!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    lm_all = np.asarray(frames.landmarks_mm)[::stride]
    t = np.asarray(frames.t_s)[::stride]
    names = progression.chords
    chord = np.asarray(frames.chord)[::stride]
    changing = np.asarray(frames.changing)[::stride]
    fps_out = (fps or (1.0 / (t[1] - t[0]) if len(t) > 1 else 1.0))
    fig, ax, lines, pts, title = _animation_figure(lm_all, neck, elev, azim)

    def update(k):
        lm = lm_all[k]
        for ln, (i, j) in zip(lines, BONES):
            ln.set_data_3d(*lm[[i, j]].T)
        pts._offsets3d = tuple(lm.T)
        title.set_text(f"t = {t[k]:.2f} s  {'-> ' if changing[k] else ''}{names[int(chord[k])]}")

    try:
        if ext == ".gif":
            from matplotlib.animation import FuncAnimation, PillowWriter

            anim = FuncAnimation(fig, update, frames=len(lm_all))
            fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".gif", dir=path.parent)
            os.close(fd)
            try:
                anim.save(tmp, writer=PillowWriter(fps=fps_out))
                check_interrupt()
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        else:
            def images():
                import cv2

                for k in range(len(lm_all)):
                    update(k)
                    fig.canvas.draw()
                    rgba = np.asarray(fig.canvas.buffer_rgba())
                    yield cv2.cvtColor(rgba[..., :3], cv2.COLOR_RGB2BGR)

            write_video(path, images(), fps_out)
    finally:
        plt.close(fig)
    return path


__all__ = ["MotionFigure", "chord_still_3d", "angles_vs_time", "energy_along_change", "save_animation"]
