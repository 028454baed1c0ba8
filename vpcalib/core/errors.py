"""Errors raised at the boundaries of vpcalib.

Every error a user can cause by bad input is an :class:`InputError`: a
``ValueError`` whose message names the file, the field (a JSON path where there
is one) and the fix. The CLI prints it as one line and exits with status 2.
"""
from __future__ import annotations


class InputError(ValueError):
    """Bad input from a user: file, field and how to fix it.

    Parameters
    ----------
    message : str
        What is wrong.
    path : str, optional
        The file that holds the bad input.
    field : str, optional
        Where in the file (a JSON path such as ``$.chords.C[0].frets``).
    fix : str, optional
        How to fix it.
    reason : str, optional
        A short machine-readable code of the refusal ("" for none), for a caller that
        decides what to try next by it (e.g. :data:`vpcalib.photos.neck_pose.MISFIT`),
        so that the wording of ``message`` is free to change. Not part of the text.
    """

    def __init__(self, message: str, *, path: str | None = None,
                 field: str | None = None, fix: str | None = None, reason: str = ""):
        self.message = message
        self.path = None if path is None else str(path)
        self.field = field
        self.fix = fix
        self.reason = reason
        super().__init__(self.one_line())

    def one_line(self) -> str:
        parts = []
        if self.path:
            parts.append(self.path)
        if self.field:
            parts.append(self.field)
        head = ": ".join(parts)
        text = f"{head}: {self.message}" if head else self.message
        if self.fix:
            text += f" (fix: {self.fix})"
        return " ".join(text.split())
