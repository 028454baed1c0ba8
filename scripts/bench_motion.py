"""Benchmark: pose generation (paper eqs. 4-6) and OpenCV rendering, one run.

    .venv/bin/python scripts/bench_motion.py [--frames 1000000] [--render-frames 300]

Prints frames per second of
  * pose generation, batched (a and palm per frame: one jitted, vmapped call),
  * full frames (+ 21 landmarks by forward kinematics and E_f, also batched),
  * the same poses one frame at a time from Python (baseline, same run),
  * OpenCV rendering at 640x480 (cylinder hand, ~740 polygons, depth order),
against the paper's figure: about 0.04 s a frame for motion generation and
drawing together on an SGI IRIS Crimson/VGX (25 fps). Goals: >= 1e6 poses/s
batched, >= 500 rendered frames/s.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

PAPER_FPS = 25.0


def best_of(fn, repeat=3):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="frames of the batched pose benchmark")
    ap.add_argument("--full-frames", type=int, default=200_000, help="frames with landmarks and E_f")
    ap.add_argument("--loop-frames", type=int, default=300, help="frames of the per-frame baseline")
    ap.add_argument("--render-frames", type=int, default=300, help="frames rendered at 640x480")
    ap.add_argument("--fps", type=float, default=60.0)
    args = ap.parse_args(argv)

    import jax

    from vpcalib.core._jax import jnp
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table
    from vpcalib.motion.animate import (
        _landmarks_energy,
        frame_times,
        parse_progression,
        plan_progression,
        poses_at,
        poses_from_table,
    )
    from vpcalib.photos.render_cv import renderer_for

    chords = ["C", "G", "Am", "F"]
    table = build_table(select(load_library("builtin"), chords), paper())
    song_s = args.frames / args.fps
    n_rep = int(np.ceil(song_s / 8.0))
    prog = parse_progression(" ".join(["C:2 G:2 Am:2 F:2"] * n_rep))
    poses = poses_from_table(table, prog.chords)
    plan = plan_progression(prog, poses)
    print(f"device: {jax.devices()[0]}; song {n_rep * 8 / 60:.0f} min, {len(prog.items)} chords")

    t = jnp.asarray(frame_times(prog.duration_s, args.fps)[:args.frames])
    n = int(t.shape[0])

    def run_poses():
        a, palm, *_ = poses_at(plan, t)
        return jax.block_until_ready((a, palm))

    run_poses()  # compile
    dt, (a, _) = best_of(run_poses)
    pose_fps = n / dt
    assert float(jnp.min(a)) >= 0 and float(jnp.max(a)) <= 1

    tf = t[:args.full_frames]

    def run_full():
        a, palm, *_ = poses_at(plan, tf)
        return jax.block_until_ready(_landmarks_energy(a, palm, poses.hand, poses.params))

    run_full()
    dt_full, _ = best_of(run_full)
    full_fps = int(tf.shape[0]) / dt_full

    # Baseline: one frame at a time from Python (numpy Hermite per frame).
    coef_a, coef_p = np.asarray(plan.coef_a), np.asarray(plan.coef_palm)
    starts, cs, cl = np.asarray(plan.slot_start_s), np.asarray(plan.change_start_s), np.asarray(plan.change_s)
    tl = np.asarray(t[:args.loop_frames])

    def run_loop():
        out = []
        for tk in tl:
            k = int(np.searchsorted(starts, tk, side="right") - 1)
            u = float(np.clip((tk - cs[k]) / cl[k], 0, 1))
            b = np.array([u ** 3, u ** 2, u, 1.0])
            out.append((np.tensordot(b, coef_a[k], 1), b @ coef_p[k]))
        return out

    dt_loop, _ = best_of(run_loop)
    loop_fps = len(tl) / dt_loop

    # Rendering at 640x480: the default mesh (16 sides x 2 rings, ~740
    # polygons like the paper's ~800) and a coarser one (1 ring).
    from vpcalib.photos.render_cv import Renderer, Style, hand_mesh

    lm = np.asarray(_landmarks_energy(*poses_at(plan, t[:args.render_frames])[:2], poses.hand, poses.params)[0])
    r0 = renderer_for(lm, width_px=640, height_px=480)
    render = {}
    for rings in (2, 1):
        r = Renderer(camera=r0.camera, neck=r0.neck, style=Style(n_rings=rings), n_frets_shown=r0.n_frets_shown)

        def run_render():
            for _ in r.render_all(lm, reuse_buffer=True):
                pass

        run_render()
        dt_r, _ = best_of(run_render)
        render[rings] = (len(lm) / dt_r, hand_mesh(lm[0], r.style).n_polygons)
    render_fps, n_poly = render[2]

    print(f"pose generation, batched ({n} frames):      {pose_fps:12.0f} frames/s  "
          f"(x{pose_fps / loop_fps:,.0f} the per-frame loop, x{pose_fps / PAPER_FPS:,.0f} the paper)")
    print(f"full frames + landmarks + E_f ({int(tf.shape[0])}): {full_fps:12.0f} frames/s  "
          f"(x{full_fps / PAPER_FPS:,.0f} the paper)")
    print(f"per-frame Python loop (baseline, {len(tl)}): {loop_fps:12.0f} frames/s")
    for rings, (fps_r, npoly) in render.items():
        print(f"OpenCV render 640x480, {npoly:3d} polygons:  {fps_r:12.0f} frames/s  "
              f"(x{fps_r / PAPER_FPS:.0f} the paper's 25 fps)")
    print(f"generation + rendering per frame:         {1e3 / full_fps + 1e3 / render_fps:8.3f} ms "
          f"(paper: 40 ms on an SGI IRIS Crimson/VGX)")
    print(f"goals: poses >= 1e6/s {'met' if pose_fps >= 1e6 else 'NOT met'}; "
          f"render >= 500 fps {'met' if render_fps >= 500 else 'NOT met'}")


if __name__ == "__main__":
    main()
