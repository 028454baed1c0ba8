"""Benchmark: neck-marker detection and pose per photo at 1280x960 (not a test).

Renders N synthetic chord photos (hand poses from the core's initial guess, so
no minimiser compile), then times in one run, per photo:

* baseline: ``cv2.aruco.ArucoDetector.detectMarkers`` alone, no corner refinement;
* detection with sub-pixel corner refinement (what vpcalib uses);
* the full ``neck_pose_from_markers`` (detection + marker-pair RANSAC + IPPE + LM);
* the same without RANSAC (all markers used).

and prints ms/photo, the ratio to the baseline, and the pose errors against
the truth. Usage::

    .venv/bin/python scripts/bench_neck_pose.py [--photos 8] [--repeat 5]
"""
from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    import cv2

    from vpcalib.core.chords import analyse, load_library
    from vpcalib.core.energy import unpack
    from vpcalib.core.neck import NeckGeometry
    from vpcalib.core.player import default_player
    from vpcalib.core.solve import initial_guess
    from vpcalib.photos.camera import Pose, pose_error
    from vpcalib.photos.neck_pose import NeckMarkerLayout, neck_pose_from_markers
    from vpcalib.photos.synth import default_camera, render_synthetic_set

    player, neck, cam = default_player(), NeckGeometry(), default_camera()
    lib = [p for p in load_library("builtin") if analyse(p, neck).status == "ok"][:args.photos]
    poses = [unpack(initial_guess(player.params, analyse(p, neck).targets, player.hand)) for p in lib]
    with tempfile.TemporaryDirectory() as d:
        s = render_synthetic_set(player, lib, d, seed=0, n_board_views=0, poses=poses)
        imgs = [cv2.imread(str(p)) for p in s.chord_images]
    truth = [Pose.from_json(p["pose"]) for p in s.truth["photos"]]
    layout = NeckMarkerLayout.default()
    plain = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    prm = cv2.aruco.DetectorParameters()
    prm.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    subpix = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), prm)

    methods = {
        "base": lambda im: plain.detectMarkers(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)),
        "sub": lambda im: subpix.detectMarkers(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)),
        "full": lambda im: neck_pose_from_markers(im, cam, layout),
        "nor": lambda im: neck_pose_from_markers(im, cam, layout, ransac_from=10 ** 6),
    }
    # Round-robin repeats, best of each: the machine is shared, so load drifts.
    best = {k: np.inf for k in methods}
    outs = {}
    for _ in range(args.repeat):
        for k, fn in methods.items():
            t0 = time.perf_counter()
            outs[k] = [fn(im) for im in imgs]
            best[k] = min(best[k], (time.perf_counter() - t0) / len(imgs) * 1e3)
    base, sub, full, nor = (best[k] for k in ("base", "sub", "full", "nor"))
    res, res2 = outs["full"], outs["nor"]
    print(f"{len(imgs)} photos {cam.image_size[0]}x{cam.image_size[1]}, best of {args.repeat} runs")
    print(f"  baseline detectMarkers (no refinement): {base:7.1f} ms/photo  x1.00")
    print(f"  detectMarkers + sub-pixel corners     : {sub:7.1f} ms/photo  x{sub / base:.2f}")
    print(f"  neck_pose_from_markers (RANSAC + LM)  : {full:7.1f} ms/photo  x{full / base:.2f}")
    print(f"  neck_pose_from_markers (no RANSAC)    : {nor:7.1f} ms/photo  x{nor / base:.2f}")
    for name, rr in (("RANSAC", res), ("no RANSAC", res2)):
        errs = np.array([pose_error(r.pose, t) for r, t in zip(rr, truth) if r.ok])
        rms = np.array([r.rms_px for r in rr if r.ok])
        print(f"  accuracy ({name}): {len(errs)}/{len(rr)} posed, translation error max "
              f"{errs[:, 0].max():.3f} mm (median {np.median(errs[:, 0]):.3f}), rotation error max "
              f"{errs[:, 1].max():.3f} deg (median {np.median(errs[:, 1]):.3f}), reprojection RMS "
              f"median {np.median(rms):.3f} px; markers used per photo "
              f"{min(len(r.marker_ids) for r in rr)}-{max(len(r.marker_ids) for r in rr)}")


if __name__ == "__main__":
    main()
