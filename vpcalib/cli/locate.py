"""``vpcalib locate``: each fingertip's (string, fret) per photo, with a confidence.

::

    vpcalib locate PHOTOS [--neck neck.json] [--landmarks ANNOTATIONS] [--chords guitar.json] --out locate.json

The neck registration comes from ``neck.json`` (``vpcalib camera --neck`` or
``--points``) or, without it, from the folder's marked frets and strings (CSV
layout), or, where nothing is marked, from the fret wires and strings found in
each photo (line detection; ``--registration lines`` forces it); each photo's
line says which (``[points]``, ``[lines]``, ...); the fingertips from a 21-point annotation file or the folder's
``*_fingers.csv``; ``--press fitted`` takes each press point from the hand fitted to the
photo (detector landmarks, the given tips, the seen pads pulled onto the string plane)
instead of the pad model (opt-in: it does not beat the pad model on the real photos,
docs/neck.md). A photo that cannot be used gets one line on stderr.
"""
from __future__ import annotations

from vpcalib.cli.args import EXIT_PARTIAL, input_dir, input_file, output_file
from vpcalib.core.errors import InputError
from vpcalib.core.io import write_json


def add_parser(sub):
    p = sub.add_parser("locate", help="fingertips -> (string, fret) per photo",
                       description="Map each fingertip to the string and fret it presses (the pad, not the "
                                   "tip end), from the neck registration and the landmarks.")
    p.add_argument("photos", type=input_dir(), help="folder of photos (CSV layout: imageN_frets/strings/fingers.csv)")
    p.add_argument("--neck", default=None, type=input_file(), help="neck.json from 'vpcalib camera --neck/--points'")
    p.add_argument("--landmarks", default=None, type=input_file(), help="21-point landmarks: annotations (COCO .json or .csv), or measurements.json from "
                   "'vpcalib measure' (its fitted landmarks); default: the folder's imageN_fingers.csv")
    p.add_argument("--chords", default=None, type=input_file(presets=("builtin",)), help="chord library (chords-db layout) to match labels against")
    p.add_argument("--labels", default=None, type=input_file(), help="chord labels (default: the folder's labels.csv/json)")
    p.add_argument("--points-model", choices=("auto", "homography", "focal"), default="auto",
                   help="registration of CSV marks without a camera (see vpcalib camera --points-model)")
    p.add_argument("--no-refine", action="store_true",
                   help="do not refit CSV-mark registrations to the strings seen in the photo")
    p.add_argument("--registration", choices=("auto", "points", "lines"), default="auto",
                   help="neck registration: auto (neck.json, else the marked frets/strings, else line "
                        "detection of the fret wires and strings); lines: line detection even where marked")
    p.add_argument("--no-decode", action="store_true",
                   help="snap each finger to its nearest cell alone (default with --chords: decode the hand's "
                        "pressed set jointly over the whole chord library)")
    p.add_argument("--press", choices=("pad", "fitted"), default="pad",
                   help="press point: pad (the tip landmark moved back along the finger, default) or fitted "
                        "(the pad of the fitted hand's distal segment: detector landmarks + the given tips, "
                        "the measure stage's fit with the pads pulled onto the string plane; the pad model "
                        "where no hand can be fitted or its pads stay > 10 mm off the plane; opt-in: it ties "
                        "the pad model on the real photos, docs/neck.md)")
    p.add_argument("--out", required=True, type=output_file(), help="locate.json")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import sys

    from vpcalib.measure.locate import locate_folder  # lazy: imports the measure stage (JAX)

    doc = locate_folder(args.photos, neck_path=args.neck, annotations=args.landmarks, chords=args.chords,
                        labels=args.labels, model=args.points_model, refine=not args.no_refine,
                        decode=not args.no_decode, registration=args.registration,
                        press=args.press)
    for ph in doc["photos"]:
        if ph["status"] != "ok":
            print(f"{ph['image']}: {ph['message']}; skipped", file=sys.stderr)
        elif not args.quiet:
            tips = ", ".join(f"{t['finger']} s{t['string']} f{t['fret']} ({t['confidence']:.2f})"
                             if t.get("pressing", True) else f"{t['finger']} free"
                             for t in ph["fingertips"] if t["visible"])
            hf = ph.get("hand_fit")
            how = "" if hf is None else (", fitted hand" if hf["status"] == "ok" else ", pad model: " + hf["message"])
            tips = f"[{ph['registration']['method']}{how}] {tips}"
            m = ph.get("chord_match", "")
            print(f"  {ph['image']}: {tips}" + (f"  [{ph.get('chord')}: "
                                                f"{'matches ' + m['id'] if m else 'no position matches'}]"
                                                if "chord_match" in ph else ""))
    s = doc["summary"]
    if s["n_located"] == 0:
        raise InputError(f"no fingertip located in any of {s['n_photos']} photos", path=args.photos,
                         fix="the photos need a neck registration and fingertip landmarks")
    write_json(args.out, doc, "locate")
    msg = f"located {s['n_located']} of {s['n_photos']} photos"
    if s["n_labelled"]:
        msg += (f"; chord matches a labelled position on {s['n_chord_match']} of {s['n_labelled']} "
                f"({100 * s['n_chord_match'] / s['n_labelled']:.0f} %)")
    print(f"{msg} -> {args.out}")
    # partial, as in measure: a skipped photo is listed above and in the output
    return EXIT_PARTIAL if any(ph["status"] != "ok" for ph in doc["photos"]) else 0
