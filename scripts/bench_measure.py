"""Benchmark (not a test): landmark detection + per-photo fit at 1280x960.

Renders a synthetic set (default player, N chords, the default two-view rig:
2 photos a chord, default camera/noise), runs the measure stage once to
compile, then again timed; prints per-image and per-shot (one chord, both
views, fitted jointly) times: detection, neck pose, and the fit with its
stages (round 1 multi-start, re-check, alternative labels, joint hand fit,
final refit), amortised over the batch; the accuracy against the truth; and
the ratio to a baseline measured in the same run: scipy ``least_squares``
(soft-L1 loss, 2-point numerical Jacobian, one shot at a time, both views,
one start, same jitted residual).

    .venv/bin/python scripts/bench_measure.py [--chords 8] [--seed 1] [--views top,side]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

DEFAULT_CHORDS = ("C", "G", "Am", "D", "E", "F", "Em", "Dm", "A", "A7", "C7", "G7", "E7", "Fmaj7", "Cadd9",
                  "Dsus2")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--chords", type=int, default=8, help="number of chord photos (<= 16)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--views", default="top,side", help="camera rig (vpcalib synth --views)")
    args = ap.parse_args()

    from vpcalib.core._jax import jax, jnp
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.hand import HandGeometry
    from vpcalib.core.player import default_player
    from vpcalib.measure.folder import MeasureOptions, measure_folder
    from vpcalib.measure.inputs import PhotoInput
    from vpcalib.measure.options import FitOptions
    from vpcalib.measure.residuals import pixel_errors, prior_residuals
    from vpcalib.measure.starts import multiview_guesses
    from vpcalib.photos.camera import Camera
    from vpcalib.photos.camera_model import CameraModel
    from vpcalib.photos.synth import RenderSettings, render_synthetic_set

    ids = list(DEFAULT_CHORDS[:args.chords])
    tmp = Path(tempfile.mkdtemp(prefix="bench_measure_"))
    views = tuple(v for v in args.views.split(",") if v)
    s = render_synthetic_set(default_player(), select(load_library("builtin"), ids), tmp, seed=args.seed,
                             n_board_views=0, settings=RenderSettings(views=views))
    truth = s.truth
    cam = Camera.from_json(truth["camera"])
    stages = _time_fit_stages()
    t0 = time.perf_counter()
    measure_folder(tmp, cam, MeasureOptions())
    t_first = time.perf_counter() - t0
    stages.clear()
    t0 = time.perf_counter()
    doc = measure_folder(tmp, cam, MeasureOptions())
    t_run = time.perf_counter() - t0
    ph = [p for p in doc["photos"] if p["status"] != "failed"]
    n = len(ph)
    n_img = sum(len(p.get("views", [p["image"]])) for p in ph)
    per_image = [d for p in ph for d in [p["diagnostics"]] + p["diagnostics"].get("views", [])]
    det_ms = np.array([d["landmarks_ms"] for d in per_image])
    neck_ms = np.array([d["neck_ms"] for d in per_image])
    fit_ms = doc["timing"]["fit_ms_per_photo"]
    fit_img_ms = 1e3 * doc["timing"]["fit_s"] / n_img

    # accuracy
    by = {p["image"]: p for p in truth["photos"]}
    th = HandGeometry.from_json(truth["player"]["hand"])
    span = np.degrees(np.asarray(th.rom_rad[..., 1] - th.rom_rad[..., 0]))
    err, seen, det_err, tips_ok, tips_n = [], [], [], 0, 0
    for p in ph:
        q = by[p["image"]]
        err.append((np.asarray(p["a"]) - np.asarray(q["a"])) * span)
        ob = np.zeros((5, 4), bool)
        for v in [p] + p["diagnostics"].get("views", []):       # seen in some view
            vis = by[v["image"]]["visible"]
            for i in range(5):
                lv = [bool(vis[1 + 4 * i + k]) for k in range(4)]
                ob[i, :2] |= lv[0] and lv[1]
                ob[i, 2] |= lv[1] and lv[2]
                ob[i, 3] |= lv[2] and lv[3]
            for i, o in enumerate(v["observed_px"]):
                if o is not None and vis[i]:
                    det_err.append(np.hypot(*(np.asarray(o) - np.asarray(by[v["image"]]["landmarks_px"][i]))))
        seen.append(ob)
        for t in p["fingertips"]:
            if t["expected_string"] is not None:
                tips_n += 1
                ok = (t["string"], t["fret"]) == (t["expected_string"], t["expected_fret"])
                tips_ok += ok
                if not ok:
                    print(f"fingertip off: {p['image']} {t['finger']}: string {t['string']} fret {t['fret']}, "
                          f"expected {t['expected_string']}/{t['expected_fret']}, height {t['height_mm']:.1f} mm, "
                          f"y {t['y_mm']:.1f} mm")
    err, seen = np.asarray(err), np.asarray(seen)
    seg = np.asarray(HandGeometry.from_json(doc["hand"]).segments_mm) / np.asarray(th.segments_mm)

    # baseline: scipy least_squares on the same detected landmarks, one shot at a time
    from scipy.optimize import least_squares

    hand = HandGeometry.from_json(doc["hand"])
    cm = CameraModel.from_camera(cam)
    opts = FitOptions()
    res_fn = jax.jit(lambda y, o: jnp.concatenate([
        jnp.ravel(jnp.where(o.visible[..., None] > 0, pixel_errors(y, hand, o, cm, opts), 0.0)),
        prior_residuals(y, opts)]))
    t_base, base_err, base_skipped = 0.0, [], 0
    for p in ph:
        q = by[p["image"]]
        vs = [p] + p["diagnostics"].get("views", [])
        xy = np.array([[o if o is not None else (np.nan, np.nan) for o in v["observed_px"]] for v in vs])
        w = np.isfinite(xy[..., 0]).astype(float)
        R = np.array([by[v["image"]]["pose"]["R"] for v in vs])
        t = np.array([by[v["image"]]["pose"]["tvec_mm"] for v in vs])
        inp = PhotoInput(xy, w, R, t, None)
        o = inp.obs()
        g = multiview_guesses(inp, hand, cm)
        if not g:          # no PnP start (palm hidden): the baseline has nothing to go on
            base_skipped += 1
            continue
        y0 = g[0]
        res_fn(jnp.asarray(y0), o).block_until_ready()
        lo = np.r_[np.zeros(20), np.full(6, -np.inf)]
        hi = np.r_[np.ones(20), np.full(6, np.inf)]
        t0 = time.perf_counter()
        r = least_squares(lambda y: np.asarray(res_fn(jnp.asarray(y), o)), np.clip(y0, lo, hi), bounds=(lo, hi),
                          loss="soft_l1", f_scale=2.5, method="trf")
        t_base += time.perf_counter() - t0
        base_err.append((r.x[:20].reshape(5, 4) - np.asarray(q["a"])) * span)
    base_ms = 1e3 * t_base / max(n - base_skipped, 1)
    base_err = np.asarray(base_err)

    import os

    print(f"shots: {n} fitted of {len(doc['photos'])} ({n_img} images, views {','.join(views)}), "
          f"{truth['image_size'][0]}x{truth['image_size'][1]} px, {jax.devices()[0].platform}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"first run (compiles) {t_first:.1f} s; second run {t_run:.2f} s in all")
    print(f"per image: detection {np.median(det_ms):.1f} ms (median), fit {fit_img_ms:.1f} ms (batched, all "
          f"rounds), detection + fit {np.median(det_ms) + fit_img_ms:.1f} ms; neck pose "
          f"{np.median(neck_ms):.1f} ms extra")
    print(f"per shot ({n_img / n:.0f} images): detection {np.median(det_ms) * n_img / n:.1f} ms, fit {fit_ms:.1f} ms, "
          f"detection + fit {np.median(det_ms) * n_img / n + fit_ms:.1f} ms; neck pose "
          f"{np.median(neck_ms) * n_img / n:.1f} ms extra")
    tot = sum(v[0] for v in stages.values())
    print("fit stages (s, batch rows): " + "; ".join(f"{k} {v[0]:.3f} ({v[1]} rows)" for k, v in stages.items())
          + f"; rest (PnP starts, python) {doc['timing']['fit_s'] - tot:.3f}")
    print(f"baseline scipy least_squares (2-point Jacobian, one shot at a time, one start): {base_ms:.1f} ms "
          f"a shot -> vpcalib fit {base_ms / fit_ms:.1f}x faster, while it does two starts a shot, re-checks, "
          f"the joint hand fit and a refit")
    print(f"accuracy: detection median {np.median(det_err):.2f} px; angle RMS over seen DOFs "
          f"{np.sqrt(np.mean(err[seen] ** 2)):.2f} deg ({seen.mean() * 100:.0f} % of DOFs), over all DOFs "
          f"{np.sqrt(np.mean(err ** 2)):.2f} deg, fingers only (no thumb) {np.sqrt(np.mean(err[:, 1:] ** 2)):.2f} deg; "
          f"baseline all DOFs {np.sqrt(np.mean(base_err ** 2)):.2f} deg ({base_skipped} photos without a start)")
    print(f"segment lengths: max |error| {100 * np.max(np.abs(seg - 1)):.2f} %; fingertips string/fret right "
          f"{tips_ok}/{tips_n}")
    print(json.dumps({"det_ms": float(np.median(det_ms)), "fit_ms": fit_ms, "baseline_ms": base_ms}))


def _time_fit_stages() -> dict:
    """Wrap the fit's batched calls to time them by stage: {stage: [seconds, rows]}.

    fit_photos is asynchronous (JAX), so the time is taken where its results are
    read (photo_fit._best_of, which converts them to numpy) and around fit_hand.
    """
    import inspect

    from vpcalib.measure import photo_fit, player

    stages: dict = {}
    best_of, fit_hand = photo_fit._best_of, player.fit_hand

    def stage_name():
        names = [f.function for f in inspect.stack()[2:8]]
        if "_choose_alternatives" in names:
            return "alternatives"
        if "_recheck" in names:
            return "re-check"
        if "_borrow_starts" in names:
            return "borrowed starts"
        return "final refit" if any(f.frame.f_locals.get("warmup") is False for f in inspect.stack()[1:3]) \
            else "round 1"

    def timed_best_of(rows, *a, **k):
        t0 = time.perf_counter()
        out = best_of(rows, *a, **k)
        e = stages.setdefault(stage_name(), [0.0, 0])
        e[0] += time.perf_counter() - t0
        e[1] += len(rows)
        return out

    def timed_fit_hand(*a, **k):
        import jax

        t0 = time.perf_counter()
        out = jax.block_until_ready(fit_hand(*a, **k))
        e = stages.setdefault("hand fit", [0.0, 0])
        e[0] += time.perf_counter() - t0
        e[1] += int(a[0].shape[0])
        return out

    photo_fit._best_of, player.fit_hand = timed_best_of, timed_fit_hand
    return stages


if __name__ == "__main__":
    main()
