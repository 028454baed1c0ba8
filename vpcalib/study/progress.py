"""The progress display of a study: one line per player, one cell per stage, updated as stages start
and end.

Drawn with tqdm (one bar per player: stages done of stages to run, the cells
in its postfix), so it updates in place on a terminal and degrades to
printed lines elsewhere.
"""
from __future__ import annotations

import sys
import threading

#: One character per stage status.
MARKS = {"ran": "done", "up-to-date": "kept", "failed": "FAILED", "blocked": "blocked"}


class ProgressTable:
    """Per-player, per-stage progress: ``started(player, stage)`` as a worker starts a stage
    ("running"), ``update(StageResult)`` as it ends.

    Parameters
    ----------
    study : vpcalib.study.spec.Study
    stream : file, optional       default stderr
    enabled : bool                False: draw nothing (``lines()`` still works)
    """

    def __init__(self, study, stream=None, enabled: bool = True):
        self.study = study
        self.cells = {p.name: {s: "waiting" for s in study.player_stages(p)} for p in study.players}
        self.bars = {}
        self._lock = threading.Lock()      # started() comes from the Dask client's event thread
        if enabled:
            from tqdm import tqdm

            width = max(len(p.name) for p in study.players)
            for k, p in enumerate(study.players):
                self.bars[p.name] = tqdm(total=len(self.cells[p.name]), desc=p.name.ljust(width), position=k,
                                         file=stream or sys.stderr, leave=True, dynamic_ncols=True,
                                         bar_format="{desc} {n_fmt}/{total_fmt} |{bar:12}| {postfix}")
                self._draw(p.name)

    def _text(self, name: str) -> str:
        return "  ".join(f"{s}:{v}" for s, v in self.cells[name].items())

    def _draw(self, name: str) -> None:
        bar = self.bars.get(name)
        if bar is not None:
            bar.n = sum(v not in ("waiting", "running") for v in self.cells[name].values())
            bar.set_postfix_str(self._text(name), refresh=True)

    def started(self, player: str, stage: str) -> None:
        with self._lock:
            cells = self.cells.get(player, {})
            if cells.get(stage) == "waiting":      # a late event never hides a result
                cells[stage] = "running"
                self._draw(player)

    def update(self, res) -> None:
        cell = MARKS.get(res.status, res.status)
        if res.status == "ran" and getattr(res, "resumed", False):
            cell = "resumed"
        with self._lock:
            self.cells[res.player][res.stage] = cell
            self._draw(res.player)

    def lines(self) -> list:
        return [f"{name}: {self._text(name)}" for name in self.cells]

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


__all__ = ["ProgressTable", "MARKS"]
