"""Metamorphic benchmark of ``vpcalib measure --landmarks detector`` on the real guitar photos.

The 60 photos of ``../shared/data/real/guitar-photos/`` are copied under each transform of
``scripts/photo_transforms.py`` (identity, upscaled to a phone's 4000 px, downscaled, turned 90
and 180 degrees, darkened, re-saved as JPEG 60, padded with a grey border) into a temp folder per
transform, the annotated fingertips, frets and strings mapped the same way (file names kept),
and ``measure_folder`` run on each. Per transform: photos fitted / failed, the fitted fingertips
within half a fret spacing of the annotated ones (``tip_agreement``; N/190, even / odd photos),
and the SILENTLY WRONG photos: status ok, no ``poor fit:`` warning, yet the tips far from the
annotated ones (median tip error over :data:`FAR_FRAC` of the hand's box diagonal, or none of
>= 3 annotated tips within half a fret). Not a test: a benchmark (~1 s a photo a transform).

    PYTHONPATH=. python scripts/measure_transforms.py [--transforms identity,rot90cw] [--jobs 2]
        [--json out.json] [--photos image102,image105] [--compare before.json] [--no-marks]

``--no-marks`` keeps the marked frets and strings out of the measured folder (the neck from line
detection, as for a phone user's photos); they still score the tips. The "neck" column counts
the photos whose neck was known, "cell/fret/n" the fingertips on the chord label's (string, fret)
and on its fret, of the n the label presses, on photos with a neck; "plane" the photos whose neck
is registered in the image but fits no pose (``neck_plane``: nearest string and fret from the
plane), and its "cell/fret/n" theirs.

All 8 transforms with --jobs 2: ~10 min on 2 cores (docs/measure.md has the table).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from photo_transforms import MEASURE_SET, TRANSFORMS, WRITE_QUALITY, transform_xy  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PHOTOS = REPO.parent / "shared" / "data" / "real" / "guitar-photos"
#: A fitted photo whose median tip error exceeds this fraction of its hand's box diagonal is wrong.
FAR_FRAC = 0.25
#: ... as is one with none of at least this many annotated tips within half a fret.
MIN_TIPS_FOR_NONE = 3
#: The warnings that say a fit kept is not to be trusted (a photo far off without one is silently wrong).
FLAGS = ("poor fit:", "uncertain hand:")


def _write_csv(path: Path, xy: np.ndarray) -> None:
    rows = ["-1.000,-1.000" if not np.all(np.isfinite(r)) else f"{r[0]:.3f},{r[1]:.3f}" for r in xy]
    path.write_text("\n".join(rows) + "\n")


def make_folder(name: str, src: Path, dst: Path, stems: list | None = None, marks_dst: Path | None = None) -> None:
    """Copies of the photos of ``src`` under transform ``name`` in ``dst`` (CSV marks mapped; into
    ``marks_dst`` instead where given, out of measure's sight)."""
    import cv2

    from vpcalib.photos.neck_csv import read_xy_csv

    t = TRANSFORMS[name]
    dst.mkdir(parents=True, exist_ok=True)
    for extra in ("labels.json",):
        if (src / extra).exists():
            shutil.copy(src / extra, dst / extra)
    for p in sorted(src.glob("image*.jpg")):
        if stems and p.stem not in stems:
            continue
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        h, w = img.shape[:2]
        if name == "identity":
            shutil.copy(p, dst / p.name)
        else:
            cv2.imwrite(str(dst / p.name), t.image(img), [cv2.IMWRITE_JPEG_QUALITY, WRITE_QUALITY])
        for kind in ("fingers", "frets", "strings"):
            c = p.with_name(f"{p.stem}_{kind}.csv")
            if c.exists():
                _write_csv((marks_dst or dst) / c.name, transform_xy(t, read_xy_csv(c), (w, h)))


def photo_rows(doc: dict, folder: Path) -> list:
    """Per photo of ``doc`` (measure_folder's) its verdicts against the annotation in ``folder``
    (the marks' folder), its neck and its fingertips on the chord label's (string, fret)."""
    from vpcalib.measure.tip_agreement import tip_agreement
    from vpcalib.photos.neck_csv import read_xy_csv

    rows = []
    for ph in doc["photos"]:
        stem = Path(ph["image"]).stem
        ann = read_xy_csv(folder / f"{stem}_fingers.csv")
        frets = read_xy_csv(folder / f"{stem}_frets.csv")
        ok = ph["status"] == "ok"
        xy = np.array(ph["landmarks_px"])[[8, 12, 16, 20]] if ok else None
        ta = tip_agreement(xy, ann, frets)
        # the fingertips' (string, fret) against the chord label's (where the neck is known)
        tips = [t for t in ph.get("fingertips", []) if t.get("expected_string") is not None]
        row = {"image": ph["image"], "status": ph["status"], "within": [bool(v) for v in ta.within],
               "message": ph.get("message", ""), "warnings": ph.get("warnings", []),
               "neck_known": bool(ph.get("neck_known")), "neck_plane": bool(ph.get("neck_plane")),
               # per labelled fingertip: (nearest string, nearest fret, the label's string, fret)
               "label_tips": [[t["nearest_string"], t["nearest_fret"], t["expected_string"], t["expected_fret"]]
                              for t in tips]}
        if ok:
            seen = np.array([o if o is not None else (np.nan, np.nan) for o in ph["observed_px"]], float)
            diag = float(np.linalg.norm(np.nanmax(seen, 0) - np.nanmin(seen, 0)))
            det = ph["diagnostics"].get("detector", {})
            row.update({"diag_px": diag, "rms_frac": ph["reproj_rms_px"] / max(diag, 1e-9),
                        "median_err_frac": float(np.median(ta.error_px)) / max(diag, 1e-9) if len(ta.error_px)
                        else float("nan"),
                        "score": det.get("score"), "variant": det.get("variant")})
            poor = any(w.startswith("poor fit:") for w in row["warnings"])
            flagged = any(w.startswith(FLAGS) for w in row["warnings"])
            far = (row["median_err_frac"] > FAR_FRAC) or (len(ta.within) >= MIN_TIPS_FOR_NONE and not ta.within.any())
            row["far"], row["poor"], row["flagged"] = bool(far), bool(poor), bool(flagged)
            row["silent"] = bool(far and not flagged)
        rows.append(row)
    return rows


def run_transform(name: str, stems: list | None = None, no_marks: bool = False) -> dict:
    """``measure_folder`` on the photos under transform ``name``: {"name", "seconds", "photos": rows}.
    ``no_marks``: the marks kept out of the measured folder (the neck from line detection)."""
    from vpcalib.measure.folder import MeasureOptions, measure_folder

    with tempfile.TemporaryDirectory(prefix=f"vpcalib-mt-{name}-") as tmp:
        folder = Path(tmp) / "photos"
        marks = Path(tmp) / "marks" if no_marks else folder
        marks.mkdir(parents=True)
        make_folder(name, PHOTOS, folder, stems, marks_dst=marks)
        t0 = time.perf_counter()
        doc = measure_folder(folder, None, MeasureOptions(landmarks="detector"))
        dt = time.perf_counter() - t0
        return {"name": name, "seconds": dt, "photos": photo_rows(doc, marks)}


def _tips(rows: list, parity: int | None = None) -> tuple:
    w = [v for r in rows for v in r["within"]
         if parity is None or int(Path(r["image"]).stem[len("image"):]) % 2 == parity]
    return int(np.sum(w)), len(w)


def summary(res: dict) -> dict:
    rows = res["photos"]
    fitted = sum(r["status"] == "ok" for r in rows)
    return {"fitted": fitted, "failed": len(rows) - fitted, "tips": _tips(rows), "even": _tips(rows, 0),
            "odd": _tips(rows, 1), "poor": sum(bool(r.get("poor")) for r in rows),
            "far": sum(bool(r.get("far")) for r in rows),
            "flagged": sum(bool(r.get("flagged", r.get("poor"))) for r in rows), "silent": [r for r in rows if r.get("silent")]}


def _label_figure(rows: list, kind: str) -> str:
    """Fingertips on the chord label's (string, fret) / on its fret / those the label presses,
    over the photos whose neck is ``kind`` (``neck_known``: a pose; ``neck_plane``: a plane in the
    image only)."""
    tips = [t for r in rows if r.get(kind) for t in r.get("label_tips", [])]
    cell = sum((ns, nf) == (es, ef) for ns, nf, es, ef in tips)
    return "%d/%d/%d" % (cell, sum(nf == ef for _, nf, _, ef in tips), len(tips))


def table(results: list, before: dict | None = None) -> str:
    lines = [f"{'transform':<10} {'fitted':>6} {'failed':>6} {'tips within half a fret':>24} {'even':>7} "
             f"{'odd':>7} {'far':>4} {'poor':>4} {'flag':>4} {'silent':>6} {'neck':>4} {'cell/fret/n':>12} {'plane':>5} "
             f"{'cell/fret/n':>12} {'s':>5}"
        + ("   before: tips  silent" if before else "")]
    for res in results:
        s = summary(res)
        n, t = s["tips"]
        line = (f"{res['name']:<10} {s['fitted']:>6} {s['failed']:>6} {f'{n}/{t} = {100 * n / max(t, 1):.1f} %':>24} "
                f"{'%d/%d' % s['even']:>7} {'%d/%d' % s['odd']:>7} {s['far']:>4} {s['poor']:>4} {s['flagged']:>4} {len(s['silent']):>6} "
                f"{sum(bool(r.get('neck_known')) for r in res['photos']):>4} "
                f"{_label_figure(res['photos'], 'neck_known'):>12} "
                f"{sum(bool(r.get('neck_plane')) for r in res['photos']):>5} {_label_figure(res['photos'], 'neck_plane'):>12} "
                f"{res['seconds']:>5.0f}")
        if before and res["name"] in before:
            b = summary(before[res["name"]])
            line += f"   {b['tips'][0]:>6}/{b['tips'][1]}  {len(b['silent']):>6}"
        lines.append(line)
    return "\n".join(lines)


def silent_list(results: list) -> str:
    lines = []
    for res in results:
        for r in summary(res)["silent"]:
            lines.append(f"  {res['name']:<10} {r['image']:<14} fit RMS {100 * r['rms_frac']:.1f} % of box, "
                         f"median tip error {100 * r['median_err_frac']:.0f} %, score {r['score'] or float('nan'):.2f}, "
                         f"{sum(r['within'])}/{len(r['within'])} tips, variant {r['variant']!r}; "
                         f"warnings: {len(r['warnings'])}")
    return "\n".join(lines) if lines else "  (none)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--transforms", default=",".join(MEASURE_SET), help="comma-separated, of: " + ", ".join(TRANSFORMS))
    ap.add_argument("--photos", default="", help="comma-separated stems (default all 60)")
    ap.add_argument("--jobs", type=int, default=1, help="transforms measured at once (processes)")
    ap.add_argument("--json", default="", help="write the per-photo results here")
    ap.add_argument("--compare", default="", help="an earlier --json: its tips and silent counts beside")
    ap.add_argument("--no-marks", action="store_true",
                    help="the frets and strings marks kept out of the measured folder: the neck from line "
                         "detection, as for a phone user's photos (the marks still score the tips)")
    args = ap.parse_args(argv)
    names = [n for n in args.transforms.split(",") if n]
    bad = [n for n in names if n not in TRANSFORMS]
    if bad:
        ap.error(f"unknown transform(s) {bad}")
    stems = [s for s in args.photos.split(",") if s] or None
    os.environ.setdefault("MPLBACKEND", "Agg")
    if args.jobs > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(args.jobs, mp_context=mp.get_context("spawn")) as ex:
            results = list(ex.map(run_transform, names, [stems] * len(names), [args.no_marks] * len(names)))
    else:
        results = [run_transform(n, stems, args.no_marks) for n in names]
    before = None
    if args.compare:
        before = {r["name"]: r for r in json.loads(Path(args.compare).read_text())}
    print(table(results, before))
    print(f"far: tips far from the annotated ones (median over {100 * FAR_FRAC:g} % of the hand's box, or none of "
          f">= {MIN_TIPS_FOR_NONE} within half a fret); poor: a 'poor fit:' warning; flag: that or 'uncertain hand:'")
    print("silently wrong (status ok, far, no 'poor fit:' or 'uncertain hand:' warning):")
    print(silent_list(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
