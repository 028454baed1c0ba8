"""What calibrate flagged in a calibration.json, read back by the stages after it.

Kept apart from :mod:`vpcalib.calibration.sanity` (which solves pose tables) so that reading
the flags imports nothing: ``vpcalib table --params calibration.json`` is a fast-start command.
"""
from __future__ import annotations

__all__ = ["calibration_flags"]


def calibration_flags(doc: dict) -> list[str]:
    """What calibrate flagged in a calibration.json, as short phrases ("does not fit its
    measurements", "does not press 14 of 14 chords"; empty for a file without the checks or
    one that passed them), for the stages that report on it after calibrate."""
    fq, us = doc.get("fit_quality") or {}, doc.get("usability") or {}
    return ((["does not fit its measurements"] if fq.get("verdict") == "misfit" else [])
            + ([] if us.get("usable", True) else
               [f"does not press {len(us.get('unpressed', []))} of {us.get('n_chords', '?')} chords"]))
