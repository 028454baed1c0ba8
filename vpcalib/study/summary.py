"""The study summary: per-player headline numbers and the population of calibrated parameters.

``OUT/study_summary.json`` (``data_schema/study_summary.schema.json``): per
player its stages' status, time and message, its files, and headline numbers
read from those files (photos fitted, calibration fit and held-out RMS,
posterior convergence, table positions solved); and per θ entry (a⁰, the
log-weights, ...) its value in every player with an interval: the posterior's
5-95 % quantiles where the player was sampled, else the Laplace
approximation's ±1.645 standard errors (``interval`` says which; null where
the calibration could not determine the entry), and its spread across
players. ``vpcalib report --study`` draws it.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from vpcalib import __version__
from vpcalib.core.io import read_json
from vpcalib.study.spec import Study
from vpcalib.study.stages import OUTPUTS, measurements_path, player_dir

Z90 = 1.6448536269514722


def _f(x):
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _headline(study: Study, out: Path, player) -> tuple[dict, dict]:
    d = player_dir(out, player)
    h, files = {}, {}
    mp = measurements_path(out, player)
    if mp.is_file():
        files["measurements"] = str(mp)
        m = read_json(mp, None)
        h["n_photos"] = len(m.get("photos", []))
        h["n_fitted"] = sum(p.get("status") != "failed" for p in m.get("photos", []))
    if (d / "calibration.json").is_file():
        files["calibration"] = str(d / "calibration.json")
        c = read_json(d / "calibration.json", None)
        res = [r["rms_deg"] for r in c.get("residuals", [])]
        h["fit_rms_deg"] = _f(np.sqrt(np.mean(np.square(res)))) if res else None
        h["heldout_rms_deg"] = _f(((c.get("holdout") or {}).get("summary") or {}).get("rms_deg_vs_measured"))
        conv = c.get("convergence") or {}
        h["calibration_converged"] = bool(conv.get("converged", False))
        h["loss"] = _f(conv.get("loss"))
    if (d / "posterior.json").is_file():
        files["chain"] = str(d / "posterior.h5")
        files["posterior"] = str(d / "posterior.json")
        p = read_json(d / "posterior.json", None)
        h["posterior_converged"] = bool(p["convergence"]["converged"])
        h["acceptance"] = _f(p["convergence"].get("acceptance"))
        h["n_steps"] = int(p["chain"]["n_steps"])
    if (d / "table.json").is_file():
        files["table"] = str(d / "table.json")
        t = read_json(d / "table.json", None)
        h["table_n"] = len(t["positions"])
        h["table_ok"] = sum(e["status"] == "ok" for e in t["positions"])
    return h, files


def _population(out: Path, players: list) -> list:
    by_name: dict = {}
    for player in players:
        d = player_dir(out, player)
        if not (d / "calibration.json").is_file():
            continue
        c = read_json(d / "calibration.json", None)
        post = {}
        if (d / "posterior.json").is_file():
            post = {e["name"]: e for e in read_json(d / "posterior.json", None)["parameters"]}
        th = c["theta"]
        for n, v, se in zip(th["names"], th["values"], th["std_errors"]):
            e = {"player": player.name, "value": float(v), "std_error": _f(se)}
            if n in post:
                q = post[n]
                e.update(median=float(q["median"]), lo=float(q["q05"]), hi=float(q["q95"]), interval="posterior 90%")
            elif e["std_error"] is not None:
                e.update(lo=float(v) - Z90 * e["std_error"], hi=float(v) + Z90 * e["std_error"],
                         interval="laplace 90%")
            else:
                e.update(lo=None, hi=None, interval=None)
            by_name.setdefault(n, []).append(e)
    out_list = []
    for n, rows in by_name.items():
        vals = np.array([r.get("median", r["value"]) for r in rows])
        out_list.append({"name": n, "n_players": len(rows), "mean": float(vals.mean()),
                         "sd": float(vals.std(ddof=1)) if len(vals) > 1 else None,
                         "min": float(vals.min()), "max": float(vals.max()), "players": rows})
    return out_list


def build_summary(study: Study, out_dir, results: dict, *, wall_s: float, scheduler: str,
                  n_workers: int | None) -> dict:
    """The study summary document from the stage results and the files on disk.

    Parameters
    ----------
    results : dict   (player, stage) -> StageResult
    """
    out = Path(out_dir)
    players = []
    for player in study.players:
        stages = []
        for s in study.player_stages(player):
            r = results.get((player.name, s))
            stages.append({"name": s, "status": r.status if r else "not run", "seconds": float(r.seconds) if r else 0.0,
                           "message": r.message if r else "", "resumed": bool(r.resumed) if r else False,
                           "host": r.host if r else "", "pid": int(r.pid) if r else 0})
        ok = all(s["status"] in ("ran", "up-to-date") for s in stages)
        head, files = _headline(study, out, player) if ok else ({}, {})
        players.append({"name": player.name, "status": "finished" if ok else "failed",
                        "dir": str(player_dir(out, player)), "stages": stages, "headline": head, "files": files})
    finished = [p for p in study.players if any(q["name"] == p.name and q["status"] == "finished" for q in players)]
    return {"format": "vpcalib.study_summary", "version": 1, "vpcalib_version": __version__,
            "study": study.path, "out_dir": str(out.resolve()), "stages": list(study.stages),
            "scheduler": scheduler, "n_workers": n_workers, "wall_s": float(wall_s),
            "finished_unix": time.time(),
            "n_players": len(players), "n_finished": len(finished),
            "outputs": {k: list(v) for k, v in OUTPUTS.items()},
            "players": players, "population": _population(out, finished)}


__all__ = ["build_summary"]
