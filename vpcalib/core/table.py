"""Chord-pose tables: the energy minimum of every position of a library.

The table is what the live system reads (``data_schema/pose_table.schema.json``):
per position its status (``ok``, ``unreachable`` or ``invalid`` with a
message), normalised angles ``a`` (finger x DOF), joint angles in radians,
palm pose, the 21 landmarks (neck frame, mm), each pressing fingertip's
error, the energies, and whether the solver converged; and, once, the
parameters and model settings that made it.
"""
from __future__ import annotations

import sys
from dataclasses import asdict

import numpy as np

from vpcalib import __version__
from vpcalib.core import aot
from vpcalib.core._jax import jax
from vpcalib.core.batch import bucket_size, chunk_starts, pad_rows
from vpcalib.core.chords import Analysis, ChordPosition, analyse, stack_targets
from vpcalib.core.compile_note import compile_notice
from vpcalib.core.hand import DOF_NAMES, FINGER_NAMES, HandGeometry, hand_from_length
from vpcalib.core.neck import N_STRINGS, NeckGeometry
from vpcalib.core.params import EnergyParams
from vpcalib.core.solve import LevenbergMarquardt, Solution, minimize_batch

#: A position whose pressing fingertip misses its target by more than this
#: (mm) is ``unreachable``.
TIP_TOLERANCE_MM = 1.5
#: Positions are solved in batches of at most this size, each padded to
#: BUCKET_QUANTUM times a power of two (:mod:`vpcalib.core.batch`), so a few
#: compiled programs serve libraries and selections of any length.
BATCH = 64
BUCKET_QUANTUM = 8


def solve_positions(analyses: list[Analysis], params: EnergyParams, hand: HandGeometry,
                    solver: LevenbergMarquardt = LevenbergMarquardt(), progress=None, *,
                    min_batch: int = 1) -> Solution:
    """Solve every analysed-ok position; returns a batched Solution in order.

    ``progress``, if given, is called with (done, total) after each batch;
    then a line also says when the solver compiles (:mod:`vpcalib.core.compile_note`).
    ``min_batch``: the batch is padded (:func:`vpcalib.core.batch.pad_rows`) to at least the
    bucket of this many rows (at most :data:`BATCH`), so a caller with a few positions can run
    the program compiled for a larger batch (``min_batch=BATCH``: the one a library's table
    uses) instead of compiling one for its size; the padding rows are solved, never returned.
    """
    ok = [a for a in analyses if a.targets is not None]
    if not ok:
        raise ValueError("no valid chord position to solve")
    if min_batch < 1:
        raise ValueError(f"min_batch must be >= 1, not {min_batch}")
    parts = []
    size = bucket_size(max(len(ok), min_batch), BUCKET_QUANTUM, BATCH)
    noted = compile_notice("solver", f"minimize_batch {size} {solver!r}") if progress else None
    for start in chunk_starts(len(ok), size):
        chunk = [a.targets for a in ok[start:start + size]]
        n = len(chunk)
        # aot: a warm start reads the traced solver instead of tracing it (0.85 s CPU)
        sol = aot.call(minimize_batch, params, stack_targets(pad_rows(chunk, size)), hand, solver=solver)
        parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], sol))
        if noted:
            noted = noted()
        if progress:
            progress(min(start + size, len(ok)), len(ok))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)


#: Landmarks of the four fingers, knuckle to tip (MediaPipe order): the joints that must stay
#: out of the board (the thumb rests behind the neck).
FINGER_JOINTS = list(range(5, 21))


def _entry_common(pos: ChordPosition) -> dict:
    return {"id": pos.id, "name": pos.name, "position": pos.index,
            "frets": list(pos.frets), "fingers": list(pos.fingers), "barres": list(pos.barres)}


def build_table(positions: list[ChordPosition], params: EnergyParams,
                hand: HandGeometry | None = None, neck: NeckGeometry | None = None,
                solver: LevenbergMarquardt = LevenbergMarquardt(), *,
                tip_tolerance_mm: float = TIP_TOLERANCE_MM, source: str = "builtin",
                params_source: str = "paper", progress=None, min_batch: int = 1) -> dict:
    """The pose table (a JSON-ready dict) of ``positions`` under ``params``.

    ``min_batch`` goes to :func:`solve_positions` (the solver's batch padding); the table has
    one entry per position given, whatever the padding.
    """
    hand = hand_from_length() if hand is None else hand
    neck = NeckGeometry() if neck is None else neck
    analyses = [analyse(p, neck) for p in positions]
    ok = [a for a in analyses if a.targets is not None]
    sol = solve_positions(ok, params, hand, solver, progress, min_batch=min_batch) if ok else None
    k_of = {id(a): k for k, a in enumerate(ok)}
    rom = np.asarray(hand.rom_rad)
    entries = []
    for an in analyses:
        e = _entry_common(an.position)
        if an.targets is None:
            e.update(status="invalid", message=an.message)
            entries.append(e)
            continue
        k = k_of[id(an)]
        a = np.asarray(sol.a[k])
        err = np.asarray(sol.tip_error_mm[k])
        press = np.asarray(an.targets.press) > 0
        barre = np.asarray(an.targets.barre)   # host arrays: indexing a jax array compiles
        finite = bool(np.all(np.isfinite(sol.y[k])) and np.isfinite(sol.energy[k]))
        worst = float(err[press].max()) if press.any() else 0.0
        if not finite:
            status, message = "unreachable", "solver produced non-finite values"
        elif worst > tip_tolerance_mm:
            f = int(np.argmax(np.where(press, err, -1)))
            status = "unreachable"
            message = (f"{FINGER_NAMES[f]} fingertip misses its target by {err[f]:.1f} mm "
                       f"(tolerance {tip_tolerance_mm} mm)")
        else:
            status, message = "ok", ""
        palm = np.asarray(sol.palm[k])
        lm = np.asarray(sol.landmarks_mm[k])
        e.update(
            status=status, message=message,
            a=a.round(9).tolist(),
            angles_rad=(rom[..., 0] + a * (rom[..., 1] - rom[..., 0])).round(9).tolist(),  # angles_rad, on the host
            palm={"position_mm": palm[:3].round(6).tolist(), "rotvec_rad": palm[3:].round(9).tolist()},
            landmarks_mm=lm.round(6).tolist(),
            pressed=[{"finger": FINGER_NAMES[f], "string": N_STRINGS - an.pressed[f][0],
                      "fret": int(an.pressed[f][1]), "barre": bool(barre[f] > 0)}
                     for f in range(5) if an.pressed[f] is not None],
            tip_error_mm={FINGER_NAMES[f]: float(err[f]) for f in range(5) if press[f]},
            energy=float(sol.energy[k]),
            energy_f=float(sol.terms.finger[k]),
            energy_terms={"finger": float(sol.terms.finger[k]), "tip": float(sol.terms.tip[k]),
                          "barre": float(sol.terms.barre[k]), "palm": float(sol.terms.palm[k])},
            converged=bool(sol.converged[k]), n_steps=int(sol.n_steps[k]),
            # the deepest finger joint (index..little, knuckle to tip) inside the board
            inside_board_mm=round(float(np.max(neck.depth_inside_board_mm(lm[FINGER_JOINTS]))), 3),
        )
        entries.append(e)
    return {
        "format": "vpcalib.pose_table", "version": 1, "vpcalib_version": __version__,
        "chords_source": str(source), "params_source": str(params_source),
        "layout": {"fingers": list(FINGER_NAMES), "dofs": [list(d) for d in DOF_NAMES],
                   "palm": "wrist position (mm, neck frame) and rotation vector (rad) on top of "
                           "vpcalib.core.hand.R_NOMINAL",
                   "landmarks": "MediaPipe 21-point order, neck frame, mm"},
        "params": params.to_json(), "hand": hand.to_json(), "neck": neck.to_json(),
        "solver": asdict(solver), "tip_tolerance_mm": tip_tolerance_mm,
        "summary": summary_counts(entries),
        "positions": entries,
    }


def summary_counts(entries: list[dict]) -> dict:
    counts = {s: sum(e["status"] == s for e in entries) for s in ("ok", "unreachable", "invalid")}
    errs = [max(e["tip_error_mm"].values()) for e in entries
            if e["status"] != "invalid" and e.get("tip_error_mm")]
    conv = [e["converged"] for e in entries if e["status"] != "invalid"]
    inside = [e.get("inside_board_mm", 0.0) for e in entries if e["status"] != "invalid"]
    return {**counts, "total": len(entries),
            "worst_tip_error_mm": float(max(errs)) if errs else 0.0,
            "not_converged": int(sum(not c for c in conv)),
            "inside_board": int(sum(d > 0 for d in inside)),
            "worst_inside_board_mm": float(max(inside, default=0.0))}


def format_summary(table: dict, out_path: str | None = None, max_lines: int = 8) -> str:
    """A few readable lines about a pose table."""
    s = table["summary"]
    slow = [e["id"] for e in table["positions"] if e["status"] != "invalid" and not e.get("converged", True)]
    lines = [f"{s['total']} positions: {s['ok']} ok, {s['unreachable']} unreachable, "
             f"{s['invalid']} invalid; worst fingertip error {s['worst_tip_error_mm']:.2f} mm"]
    if s.get("inside_board"):
        deep = sorted((e for e in table["positions"] if e["status"] != "invalid" and e.get("inside_board_mm", 0) > 0),
                      key=lambda e: -e["inside_board_mm"])
        lines.append(f"  {s['inside_board']} with a finger joint inside the fretboard (the energy has no clearance "
                     f"term: docs/motion.md), deepest {s['worst_inside_board_mm']:.1f} mm: "
                     + ", ".join(f"{e['id']} {e['inside_board_mm']:.0f} mm" for e in deep[:4]))
    if s["not_converged"]:
        # their status stands (tip errors are checked as for any pose); only the energy's last
        # digits may still fall with more steps
        lines.append(f"  {s['not_converged']} not converged within the solver's step cap ("
                     + ", ".join(slow[:4]) + (f" +{len(slow) - 4} more" if len(slow) > 4 else "")
                     + "): 'converged': false in the table; the pose is the last step's, its tip errors "
                     "checked as for the others")
    reasons: dict[str, list[dict]] = {}
    for e in table["positions"]:
        if e["status"] != "ok":
            reasons.setdefault(e["status"] + ": " + _reason_class(e["message"]), []).append(e)
    for key, es in sorted(reasons.items(), key=lambda kv: -len(kv[1]))[:max_lines]:
        # the class's wording with the first one's own numbers, then the others' ids
        more = f" (+{len(es) - 3} more)" if len(es) > 3 else ""
        lines.append(f"  {len(es):5d} {es[0]['status']}: {es[0]['id']}: {es[0]['message']}"
                     + (f"; also {', '.join(e['id'] for e in es[1:3])}{more}" if len(es) > 1 else ""))
    oks = [e for e in table["positions"] if e["status"] == "ok"][:6]
    if oks:
        lines.append("  id        energy  E_f    worst tip (mm)")
        for e in oks:
            worst = max(e["tip_error_mm"].values()) if e["tip_error_mm"] else 0.0
            lines.append(f"  {e['id']:8s} {e['energy']:7.2f} {e['energy_f']:6.2f} {worst:6.3f}")
    if out_path:
        lines.append(f"wrote {out_path}")
    return "\n".join(lines)


def _reason_class(msg: str) -> str:
    # Group messages by their wording, numbers and names stripped.
    import re

    return re.sub(r"\d+(\.\d+)?", "N", re.sub(r"\b(thumb|index|middle|ring|little)\b", "FINGER", msg))


def progress_printer(label: str, stream=None):
    """A (done, total) callback that prints one updating line to stderr."""
    stream = sys.stderr if stream is None else stream

    def cb(done, total):
        stream.write(f"\r{label}: {done}/{total}")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return cb
