"""Where each fingertip presses: photos + neck registration + landmarks -> (string, fret).

**Tip is not press point.** A fingertip landmark (annotated or detected) marks
the END of the fingertip as seen in the photo; the string is pressed by the
pad of the distal segment, about a fingertip radius back along the finger.
:func:`press_points_mm` models that on the string plane (neck frame, mm): the
press point is the tip's string-plane point moved :data:`PAD_BACK_MM` back
along the finger, the direction being

* from the tip towards the DIP joint (landmark ``*_dip``) where the DIP is
  known (a 21-point annotation or a fitted hand: ``vpcalib measure`` applies
  the same offset to the fitted distal segment, see :func:`pad_point_mm`);
* otherwise +y, towards the 1st string: a fretting hand's fingers reach over
  the fretboard from the treble side (the palm is below the neck), so their
  ends point towards the 6th string.

:data:`PAD_BACK_MM` is measured, not guessed: on the 59 registered real photos
of ``../shared/data/real/guitar-photos`` (homography from the marked frets and
strings), the annotated tip mapped to the string plane lies a median 0.42
string spacings (about 3 mm at frets 1-3; index 0.41, middle 0.46, ring 0.47,
little 0.25) towards the 6th string from the string the labelled chord's best
matching chords-db position puts it on. The spread is large (interquartile
range about 0.5 spacings), so a single offset leaves many tips near a cell
border: see the confidence.

**From the fitted hand** (``press="fitted"``, ``vpcalib locate --press fitted``): where the
photo's hand can be fitted (:mod:`vpcalib.measure.fitted_press`), the press point is the pad
of the fitted distal segment on the string plane (``press: "fitted_hand"``); the pad model
above elsewhere (``press: "pad_model"``, the photo's ``hand_fit`` says why). Opt-in: on the
real photos it is not better than the pad model (docs/neck.md).

**Confidence** of a (string, fret): the probability mass of the press point's
uncertainty (Gaussian, :data:`PAD_SD_MM` for the offset model combined with the
registration's RMS mapped to mm at that point) inside the (string, fret) cell
(half-way to the neighbouring strings; between the fret wires).

The locate document (``data_schema/locate.schema.json``)::

    {"format": "vpcalib.locate", "version": 1, "neck": {...},
     "photos": [{"image", "status": "ok"|"failed", "message"?, "chord"?,
                 "registration": {"method", "model", "rms_px"},
                 "fingertips": [{"finger", "visible", "string", "fret", "confidence",
                                 "x_mm", "y_mm", "on_board", "press": "pad_model"}],
                 "chord_match": {"position": k, "id"} or null}],
     "summary": {"n_photos", "n_located", "n_labelled", "n_chord_match"}}
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpcalib.core.chords import ChordPosition, load_library
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.measure.chord_decode import cell_log_mass, decode_positions, position_table
from vpcalib.measure.contact import DIP_IDX, TIP_IDX
from vpcalib.measure.fitted_press import FittedPress, fitted_press_points
from vpcalib.measure.folder import LABEL_FILES, label_for, read_labels
from vpcalib.measure.press import PAD_BACK_MM, PAD_SD_MM, pad_point_mm  # noqa: F401 (re-export)
from vpcalib.photos.camera import Camera
from vpcalib.photos.image_io import by_name_key, list_images, name_key, try_read_image
from vpcalib.photos.landmarks import read_annotations, read_coco
from vpcalib.photos.neck_csv import csv_fingertips, is_csv_folder, read_csv_folder
from vpcalib.photos.neck_detect import register_lines
from vpcalib.photos.neck_lines import refine_with_strings
from vpcalib.photos.neck_pose import (
    Registration,
    image_to_neck_mm,
    neck_to_string_fret,
    register_points,
    registration_from_json,
)

#: Fingers in the order of the CSV layout and of chord files' finger numbers 1..4.
LOCATE_FINGERS = ("index", "middle", "ring", "little")


def press_points_mm(tips_px, reg: Registration, dips_px=None, *, back_mm: float = PAD_BACK_MM) -> np.ndarray:
    """String-plane press points (F, 2) mm (x, y) of fingertip ends (F, 2) px (NaN rows stay NaN).

    ``dips_px`` (F, 2), optional: the DIP joints; where given, the pad lies
    back along tip -> DIP (both mapped to the plane); else along +y.
    """
    tips = np.asarray(tips_px, float).reshape(-1, 2)
    out = np.full((len(tips), 2), np.nan)
    vis = np.all(np.isfinite(tips), axis=1)
    if not vis.any():
        return out
    t_mm = image_to_neck_mm(tips[vis], reg)
    direction = np.tile([0.0, 1.0], (len(t_mm), 1))
    if dips_px is not None:
        dips = np.asarray(dips_px, float).reshape(-1, 2)[vis]
        ok = np.all(np.isfinite(dips), axis=1)
        if ok.any():
            d = image_to_neck_mm(dips[ok], reg) - t_mm[ok]
            n = np.linalg.norm(d, axis=1, keepdims=True)
            direction[ok] = np.where(n > 1e-6, d / np.where(n > 1e-6, n, 1.0), direction[ok])
    out[vis] = t_mm + back_mm * direction
    return out


def _mm_per_px(uv, reg: Registration) -> float:
    """Local scale of the image -> plane mapping at ``uv`` (sqrt |det J|), mm/px."""
    p = np.array([uv, uv + [1.0, 0.0], uv + [0.0, 1.0]], float)
    q = image_to_neck_mm(p, reg)
    J = np.column_stack([q[1] - q[0], q[2] - q[0]])
    return float(math.sqrt(abs(np.linalg.det(J))))


def cell_confidence(x_mm: float, y_mm: float, sd_mm: float, neck: NeckGeometry) -> tuple:
    """((string index, fret), probability) of the cell holding the point, under a
    Gaussian of ``sd_mm`` on both axes (the cell of :func:`cell_log_mass`, which
    defines the cell boundaries for the decode too)."""
    sf = neck_to_string_fret(x_mm, y_mm, neck)
    log_mass = cell_log_mass(float(x_mm), float(y_mm), sd_mm, neck, neck.n_frets + 1)
    # every fret past the last wire is the one open-ended cell beyond it
    return sf, float(np.exp(log_mass[sf.string_index, min(sf.fret, neck.n_frets + 1)]))


@dataclass(frozen=True)
class TipLocation:
    """One fingertip's press point and its (string, fret)."""

    finger: str
    visible: bool
    string_number: int | None = None
    fret: int | None = None
    confidence: float | None = None
    x_mm: float | None = None
    y_mm: float | None = None
    on_board: bool = False
    press: str = "pad_model"
    sd_mm: float | None = None
    pressing: bool = True
    snap: str = "cell"

    def to_json(self) -> dict:
        d = {"finger": self.finger, "visible": self.visible}
        if self.visible:
            d.update(string=self.string_number, fret=self.fret, confidence=self.confidence, x_mm=self.x_mm,
                     y_mm=self.y_mm, on_board=self.on_board, press=self.press, pressing=self.pressing,
                     snap=self.snap)
        return d


def locate_tips(tips_px, reg: Registration, neck: NeckGeometry, dips_px=None, *,
                back_mm: float = PAD_BACK_MM, pad_sd_mm: float = PAD_SD_MM, fingers=LOCATE_FINGERS,
                fitted_mm=None) -> list:
    """:class:`TipLocation` of each fingertip end (F, 2) px (NaN = not visible).

    ``fitted_mm`` (F, 2) mm, optional: the fitted hand's press points
    (:mod:`vpcalib.measure.fitted_press`); used (``press="fitted_hand"``) for the visible
    fingers where finite, the pad model elsewhere.
    """
    tips = np.asarray(tips_px, float).reshape(-1, 2)
    press = press_points_mm(tips, reg, dips_px, back_mm=back_mm)
    how = ["pad_model"] * len(tips)
    if fitted_mm is not None:
        fm = np.asarray(fitted_mm, float).reshape(-1, 2)
        for k in range(len(tips)):
            if np.all(np.isfinite(press[k])) and np.all(np.isfinite(fm[k])):
                press[k], how[k] = fm[k], "fitted_hand"
    out = []
    for k, name in enumerate(fingers):
        if not np.all(np.isfinite(press[k])):
            out.append(TipLocation(name, False))
            continue
        sd = math.hypot(pad_sd_mm, reg.rms_px * _mm_per_px(tips[k], reg))
        sf, p = cell_confidence(press[k, 0], press[k, 1], sd, neck)
        out.append(TipLocation(name, True, sf.string_number, sf.fret, round(p, 4), float(press[k, 0]),
                               float(press[k, 1]), sf.on_board, press=how[k], sd_mm=float(sd)))
    return out


def decode_tips(located: list, neck: NeckGeometry, positions: list, table=None, **kw) -> tuple:
    """``located`` with each visible finger's (string, fret) decoded jointly over a chord
    library (:func:`vpcalib.measure.chord_decode.decode_positions`): a finger the best
    position leaves free gets ``pressing=False``; ``kw``: ``free_logp``, ``max_loss_nats``. Returns (tips, decode info dict); the
    tips are unchanged (``snap="cell"``) where the decode is refused."""
    table = position_table(positions, position_tips) if table is None else table
    press = np.array([[t.x_mm, t.y_mm] if t.visible else [np.nan, np.nan] for t in located], float)
    sd = np.array([t.sd_mm if t.visible else 1.0 for t in located], float)
    d = decode_positions(press, sd, neck, table, **kw)
    info = {"share": round(d["share"], 4), "loss_nats": None if d["loss_nats"] is None else round(d["loss_nats"], 3),
            "id": None if d["best"] is None else positions[d["best"]].id}
    if d["best"] is None:
        return located, info
    out = []
    for k, t in enumerate(located):
        if not t.visible:
            out.append(t)
        elif d["cells"][k] is None:
            out.append(dataclasses.replace(t, pressing=False, snap="library"))
        else:
            sn, n = d["cells"][k]
            out.append(dataclasses.replace(t, string_number=sn, fret=n, pressing=True, snap="library"))
    return out, info


def position_tips(pos: ChordPosition) -> dict:
    """Finger number (1..4) -> (string number, fret) where that finger's END lies in a
    position: its string nearest the 6th (a barre's tip is at its bass end)."""
    out = {}
    for s in range(N_STRINGS):               # index 0 = 6th string first
        f = int(pos.fingers[s])
        if f >= 1 and pos.frets[s] > 0 and f not in out:
            out[f] = (N_STRINGS - s, int(pos.frets[s]))
    return out


def match_chord(located: list, positions: list) -> ChordPosition | None:
    """The first position whose pressed (string, fret) set equals the located one.

    Compared over the visible fingers (index..little, in ``located`` order):
    every visible finger must press where the position puts its tip (a
    visible finger the position does not use is a mismatch); fingers the
    photo does not show are not compared. None when nothing matches or no
    finger is visible.
    """
    seen = {k + 1: (t.string_number, t.fret) for k, t in enumerate(located) if t.visible and t.pressing}
    free = {k + 1 for k, t in enumerate(located) if t.visible and not t.pressing}
    if not seen:
        return None
    for pos in positions:
        want = position_tips(pos)
        if all(f in want and want[f] == sf for f, sf in seen.items()) and not free & set(want):
            return pos
    return None


def _line_registrations(folder: Path, neck: NeckGeometry) -> tuple:
    """({image: Registration or error str}, {image: "lines"}) by line detection
    (:func:`vpcalib.photos.neck_detect.register_lines`) for every photo of ``folder``."""
    regs, methods = {}, {}
    for path in list_images(folder):
        methods[path.name] = "lines"
        img, why = try_read_image(path)
        if img is None:
            regs[path.name] = why
            continue
        try:
            regs[path.name] = register_lines(img, neck)
        except InputError as e:
            regs[path.name] = f"line detection refused: {e.message}"
    return regs, methods


def _registrations(folder: Path, neck_path, model: str, refine: bool = True, registration: str = "auto") -> tuple:
    """({image: Registration or error str}, NeckGeometry, {image: method}) from a
    neck.json or, without one, from the folder's CSV marks (refined with the strings
    seen in each photo unless ``refine`` is False), or, without marks (or with
    ``registration="lines"``), by line detection."""
    if registration not in ("auto", "points", "lines"):
        raise ValueError(f"registration must be auto, points or lines, got {registration!r}")
    regs, methods = {}, {}
    if neck_path is not None and registration != "lines":
        doc = read_json(neck_path, "neck_points")
        if doc.get("format") != "vpcalib.neck_points":
            raise InputError("not a neck registration file", path=str(neck_path), field="$.format",
                             fix="give the neck.json of 'vpcalib camera --neck' or '--points'")
        neck = NeckGeometry.from_json(doc["neck"]) if "neck" in doc else NeckGeometry()
        cam = Camera.from_json(doc["camera"]) if "camera" in doc else None
        for ph in doc.get("photos", []):
            name = Path(ph["image"]).name
            methods[name] = ph.get("method", "points")
            try:
                regs[name] = registration_from_json(ph, cam)
            except InputError as e:
                regs[name] = e.message
        return regs, neck, methods
    neck = NeckGeometry()
    if registration == "lines" or (registration == "auto" and not is_csv_folder(folder)):
        regs, methods = _line_registrations(folder, neck)
        if not regs:
            raise InputError("no neck registration: no photos in the folder, no --neck neck.json and no "
                             "marked imageN_frets.csv / imageN_strings.csv", path=str(folder),
                             fix="run 'vpcalib camera --neck' (ArUco strips) or 'vpcalib camera --points'")
        return regs, neck, methods
    if not is_csv_folder(folder):
        raise InputError("no neck registration: give --neck neck.json, or a folder with the marked "
                         "imageN_frets.csv / imageN_strings.csv", path=str(folder),
                         fix="run 'vpcalib camera --neck' (ArUco strips) or 'vpcalib camera --points'")
    for k, ph in enumerate(read_csv_folder(folder)["photos"]):
        methods[ph["image"]] = "points"
        try:
            reg = register_points(ph["points"], neck, image_size=ph.get("image_size"), model=model,
                                  where=f"{ph['image']}: points")
        except InputError as e:
            regs[ph["image"]] = e.message
            continue
        img = try_read_image(folder / ph["image"], "gray")[0] if refine else None
        regs[ph["image"]] = reg if img is None else refine_with_strings(img, reg, neck, reg.extra["points"])
    return regs, neck, methods


def _landmarks(folder: Path, annotations, images) -> dict:
    """{image: (tips (4, 2), dips (4, 2) or None)} from an annotation file (21 points)
    or the folder's ``*_fingers.csv``."""
    out = {}
    if annotations is None:
        for name in images:
            t = csv_fingertips(folder / name)
            if t is not None:
                out[name] = (t, None)
        return out
    if Path(annotations).suffix.lower() == ".json":
        doc = read_json(annotations, None)          # parsed once: measure's output or COCO
        if isinstance(doc, dict) and doc.get("format") == "vpcalib.measurements":
            # `vpcalib measure`'s output: each fitted photo's landmarks as the fit reprojects them
            for ph in doc.get("photos", []):
                if ph.get("status") != "failed" and ph.get("landmarks_px"):
                    xy = np.asarray(ph["landmarks_px"], float).reshape(-1, 2)
                    out[Path(ph["image"]).name] = (xy[list(TIP_IDX)], xy[list(DIP_IDX)])
            return out
        ann = read_coco(annotations, doc=doc)
    else:
        ann = read_annotations(annotations)
    for name, lm in ann.points.items():
        xy = np.where((lm.weight > 0)[:, None], lm.xy_px, np.nan)
        out[Path(name).name] = (xy[list(TIP_IDX)], xy[list(DIP_IDX)])
    return out


def locate_folder(folder, *, neck_path=None, annotations=None, chords=None, labels=None,
                  model: str = "auto", refine: bool = True, decode: bool = True,
                  registration: str = "auto", press: str = "pad", detector=None, fitted: dict | None = None) -> dict:
    """Per photo, each fingertip's (string, fret) with a confidence: the locate document.

    Parameters
    ----------
    folder : path
        The photos' folder (the CSV layout: marks, fingertips, labels.json).
    neck_path : path, optional
        ``neck.json`` from ``vpcalib camera --neck`` / ``--points``; default: register the
        folder's CSV marks.
    annotations : path, optional
        21-point landmarks (COCO .json or .csv); default: the folder's ``*_fingers.csv``.
    chords : path, optional
        A chord library (chords-db layout) to match the labelled chord against.
    labels : path, optional
        Chord labels (default: the folder's labels.csv / labels.json).
    model : str
        Unknown camera: the registration model (:func:`register_points`).
    refine : bool
        Refit CSV-mark registrations to the strings seen in the photo
        (:func:`vpcalib.photos.neck_lines.refine_with_strings`).
    registration : {"auto", "points", "lines"}
        ``auto``: ``neck_path``, else the folder's marks, else line detection
        (:mod:`vpcalib.photos.neck_detect`) for photos with no marks; ``lines``: line
        detection for every photo, marks ignored (to evaluate it against them).
    decode : bool
        With ``chords``: decode each photo's pressed set jointly over the WHOLE library
        (:func:`decode_tips`; the label is used only to score the result).
    press : {"pad", "fitted"}
        ``pad``: the pad model on the tip landmarks (:func:`press_points_mm`);
        ``fitted``: the pads of the fitted hand where one can be fitted
        (:func:`vpcalib.measure.fitted_press.fitted_press_points`: detector landmarks,
        annotated tips, the measure stage's fit), the pad model elsewhere.
    detector : HandDetector, optional
        For ``press="fitted"`` (default: the MediaPipe cascade).
    fitted : dict, optional
        For ``press="fitted"``: a cache of the hand fits (image name -> FittedPress or why
        not); filled on first use when empty, reused as it is when filled (the same folder).
    """
    if press not in ("pad", "fitted"):
        raise ValueError(f"press must be 'pad' or 'fitted', got {press!r}")
    folder = Path(folder)
    t0 = time.perf_counter()
    regs, neck, methods = _registrations(folder, neck_path, model, refine, registration)
    t_reg = time.perf_counter() - t0
    # matched by name_key: a name typed in an annotation file finds a photo named on macOS (NFD)
    by_key = by_name_key(_landmarks(folder, annotations, list(regs)))
    lms = {n: by_key[name_key(n)] for n in regs if name_key(n) in by_key}
    lab = read_labels(folder, labels)[0] if (labels or any((folder / n).exists() for n in LABEL_FILES)) else {}
    fitted = {} if fitted is None else fitted
    if press == "fitted" and not fitted:
        fitted.update(fitted_press_points(folder, regs, {n: lms[n][0] for n in lms}, neck, detector=detector))
    library = load_library(chords) if chords else None
    table = position_table(library, position_tips) if (library and decode) else None
    photos, n_loc, n_lab, n_match = [], 0, 0, 0
    t1 = time.perf_counter()
    for name in sorted(regs, key=lambda n: (len(n), n)):
        reg = regs[name]
        entry = {"image": name}
        chord = label_for(lab, name)
        if chord:
            entry["chord"] = chord
        if isinstance(reg, str):
            photos.append(dict(entry, status="failed", message=reg))
            continue
        entry["registration"] = {"method": methods.get(name, "points"), "model": reg.extra.get("model", ""),
                                 "rms_px": float(reg.rms_px)}
        fp = fitted.get(name) if press == "fitted" else None
        if name not in lms:
            photos.append(dict(entry, status="failed", message="no landmarks for this photo (give its "
                               "<stem>_fingers.csv, or --landmarks: annotations, or measure's measurements.json)"))
            continue
        tips, dips = lms[name]
        loc = locate_tips(tips, reg, neck, dips, fitted_mm=fp.pads_mm() if isinstance(fp, FittedPress) else None)
        if press == "fitted":
            entry["hand_fit"] = ({"status": "ok", "reproj_rms_px": fp.reproj_rms_px, "focal_px": fp.focal_px,
                                  "pad_height_mm": [float(h) for h in fp.pad_height_mm()]}
                                 if isinstance(fp, FittedPress) else {"status": "failed", "message": str(fp)})
        if table is not None:
            loc, entry["decode"] = decode_tips(loc, neck, library, table)
        n_loc += 1
        entry.update(status="ok", fingertips=[t.to_json() for t in loc])
        if library is not None and chord:
            pos = [p for p in library if p.name == chord or p.id == chord]
            if pos:
                n_lab += 1
                m = match_chord(loc, pos)
                n_match += m is not None
                entry["chord_match"] = None if m is None else {"position": int(m.index), "id": m.id}
            else:
                entry["message"] = f"chord {chord!r} not in the chord library"
        photos.append(entry)
    t_loc = time.perf_counter() - t1
    return {"format": "vpcalib.locate", "version": 1, "neck": neck.to_json(), "pad_back_mm": PAD_BACK_MM,
            "press": press,
            "photos": photos,
            "summary": {"n_photos": len(photos), "n_located": n_loc, "n_labelled": n_lab,
                        "n_chord_match": n_match,
                        "ms_per_photo": 1000.0 * (t_reg + t_loc) / max(len(photos), 1)}}
