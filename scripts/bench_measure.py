"""Benchmark (not a test): landmark detection + per-photo fit at 1280x960.

Renders a synthetic set (default player, N chords, default camera/noise),
runs the measure stage once to compile, then again timed; prints per-photo
times (detection, neck pose, fit incl. multi-start, re-check and the joint
segment-length fit, amortised over the batch), the accuracy against the
truth, and the ratio to a baseline measured in the same run: scipy
``least_squares`` (soft-L1 loss, 2-point numerical Jacobian, one photo at a
time, same start and same jitted residual).

    .venv/bin/python scripts/bench_measure.py [--chords 8] [--seed 1]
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
    args = ap.parse_args()

    from vpcalib._jax import jax, jnp
    from vpcalib import fit as F
    from vpcalib.camera import Camera
    from vpcalib.chords import load_library, select
    from vpcalib.hand import HandGeometry
    from vpcalib.measure import MeasureOptions, measure_folder
    from vpcalib.player import default_player
    from vpcalib.synth import render_synthetic_set

    ids = list(DEFAULT_CHORDS[:args.chords])
    tmp = Path(tempfile.mkdtemp(prefix="bench_measure_"))
    s = render_synthetic_set(default_player(), select(load_library("builtin"), ids), tmp, seed=args.seed,
                             n_board_views=0)
    truth = s.truth
    cam = Camera.from_json(truth["camera"])
    t0 = time.perf_counter()
    measure_folder(tmp, cam, MeasureOptions())
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    doc = measure_folder(tmp, cam, MeasureOptions())
    t_run = time.perf_counter() - t0
    ph = [p for p in doc["photos"] if p["status"] != "failed"]
    n = len(ph)
    det_ms = np.array([p["diagnostics"]["landmarks_ms"] for p in ph])
    neck_ms = np.array([p["diagnostics"]["neck_ms"] for p in ph])
    fit_ms = doc["timing"]["fit_ms_per_photo"]

    # accuracy
    by = {p["image"]: p for p in truth["photos"]}
    th = HandGeometry.from_json(truth["player"]["hand"])
    span = np.degrees(np.asarray(th.rom_rad[..., 1] - th.rom_rad[..., 0]))
    err, seen, det_err, tips_ok, tips_n = [], [], [], 0, 0
    for p in ph:
        q = by[p["image"]]
        err.append((np.asarray(p["a"]) - np.asarray(q["a"])) * span)
        vis = q["visible"]
        ob = np.zeros((5, 4), bool)
        for i in range(5):
            lv = [bool(vis[1 + 4 * i + k]) for k in range(4)]
            ob[i, :2] = lv[0] and lv[1]
            ob[i, 2] = lv[1] and lv[2]
            ob[i, 3] = lv[2] and lv[3]
        seen.append(ob)
        for i, o in enumerate(p["observed_px"]):
            if o is not None and vis[i]:
                det_err.append(np.hypot(*(np.asarray(o) - np.asarray(q["landmarks_px"][i]))))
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

    # baseline: scipy least_squares on the same detected landmarks, one photo at a time
    from scipy.optimize import least_squares

    from vpcalib.landmarks import detect_markers
    import cv2

    hand = HandGeometry.from_json(doc["hand"])
    cm = F.CameraModel.from_arrays(cam.K, cam.dist)
    opts = F.FitOptions()
    res_fn = jax.jit(lambda y, o: jnp.concatenate([
        jnp.ravel(jnp.where(o.visible[:, None] > 0, F._pixel_errors(y, hand, o, cm, opts), 0.0)),
        F._prior_res(y, opts)]))
    t_base, base_err, base_skipped = 0.0, [], 0
    for p in ph:
        q = by[p["image"]]
        lm = detect_markers(cv2.imread(str(tmp / p["image"])))
        pose = q["pose"]
        R = np.asarray(pose["R"])
        inp = F.PhotoInput(lm.xy_px, lm.weight, R, np.asarray(pose["tvec_mm"]), None)
        o = inp.obs()
        g = F.initial_guesses(lm.xy_px, lm.weight, hand, cm, R, np.asarray(pose["tvec_mm"]))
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

    print(f"photos: {n} fitted of {len(doc['photos'])}, {truth['image_size'][0]}x{truth['image_size'][1]} px, "
          f"{jax.devices()[0].platform}")
    print(f"first run (compiles) {t_first:.1f} s; second run {t_run:.2f} s in all")
    print(f"per photo: detection {np.median(det_ms):.1f} ms (median), fit {fit_ms:.1f} ms (batched, all rounds), "
          f"detection + fit {np.median(det_ms) + fit_ms:.1f} ms; neck pose {np.median(neck_ms):.1f} ms extra")
    print(f"baseline scipy least_squares (2-point Jacobian, one photo at a time, one start): {base_ms:.1f} ms "
          f"a photo -> vpcalib fit {base_ms / fit_ms:.1f}x faster, while it does two fits a photo (PnP "
          f"mirror starts) twice (before and after the hand fit), re-checks and the joint hand fit")
    print(f"accuracy: detection median {np.median(det_err):.2f} px; angle RMS over seen DOFs "
          f"{np.sqrt(np.mean(err[seen] ** 2)):.2f} deg ({seen.mean() * 100:.0f} % of DOFs), over all DOFs "
          f"{np.sqrt(np.mean(err ** 2)):.2f} deg, fingers only (no thumb) {np.sqrt(np.mean(err[:, 1:] ** 2)):.2f} deg; "
          f"baseline all DOFs {np.sqrt(np.mean(base_err ** 2)):.2f} deg ({base_skipped} photos without a start)")
    print(f"segment lengths: max |error| {100 * np.max(np.abs(seg - 1)):.2f} %; fingertips string/fret right "
          f"{tips_ok}/{tips_n}")
    print(json.dumps({"det_ms": float(np.median(det_ms)), "fit_ms": fit_ms, "baseline_ms": base_ms}))


if __name__ == "__main__":
    main()
