"""Guitar neck geometry (DESIGN §4).

Neck frame, millimetres: origin at the nut on the centre line, x along the
neck towards the body, y across the fretboard from the 6th (low E) string to
the 1st, z out of the fretboard; the strings lie in the plane
z = ``string_height_mm``. Strings are indexed as chord files list them:
index 0 is the 6th string, index 5 the 1st.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

N_STRINGS = 6


#: The fretboard's surface below the string plane, mm (string action plus fret height, taken
#: generously): a finger joint deeper than this over the board is inside it.
BOARD_BELOW_STRINGS_MM = 5.0


@dataclass(frozen=True)
class NeckGeometry:
    """A guitar neck.

    Attributes
    ----------
    scale_length_mm : float
        Nut to saddle, mm. 648 (25.5 in, steel string) by default; 650 for a
        classical guitar.
    nut_spacing_mm : float
        Distance between the outer strings (6th to 1st) at the nut, mm.
    saddle_spacing_mm : float
        The same at the saddle, mm; strings fan linearly between the two.
    behind_fret : float
        k in x = x_n - k (x_n - x_{n-1}): where a fretted note is pressed,
        as a fraction of the fret spacing behind fret n.
    string_height_mm : float
        Height of the string plane above z = 0 (0: the plane *is* z = 0).
    n_frets : int
        Number of frets on the neck.
    width_nut_mm, width_body_mm : float
        Fretboard width at the nut and at the last fret, for drawing and
        for marker placement.
    """

    scale_length_mm: float = 648.0
    nut_spacing_mm: float = 35.0
    saddle_spacing_mm: float = 52.0
    behind_fret: float = 0.3
    string_height_mm: float = 0.0
    n_frets: int = 20
    width_nut_mm: float = 43.0
    width_body_mm: float = 56.0

    def __post_init__(self):
        for name in ("scale_length_mm", "nut_spacing_mm", "saddle_spacing_mm",
                     "width_nut_mm", "width_body_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"NeckGeometry.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.behind_fret < 1.0:
            raise ValueError(f"NeckGeometry.behind_fret must be in [0, 1), got {self.behind_fret!r}")

    def fret_x(self, n):
        """x (mm) of fret ``n`` (0 = nut): L (1 - 2^(-n/12))."""
        return self.scale_length_mm * (1.0 - 2.0 ** (-np.asarray(n, dtype=float) / 12.0))

    def press_x(self, n):
        """x (mm) where a note at fret ``n`` >= 1 is pressed, just behind the fret."""
        n = np.asarray(n, dtype=float)
        xn, xp = self.fret_x(n), self.fret_x(n - 1)
        return xn - self.behind_fret * (xn - xp)

    def string_y(self, s, x):
        """y (mm) of string index ``s`` (0 = 6th string) at position ``x`` (mm)."""
        s = np.asarray(s, dtype=float)
        frac = np.asarray(x, dtype=float) / self.scale_length_mm
        spacing = self.nut_spacing_mm + frac * (self.saddle_spacing_mm - self.nut_spacing_mm)
        return (s / (N_STRINGS - 1) - 0.5) * spacing

    def target(self, s, n):
        """Neck-frame point (mm, shape (..., 3)) where string ``s`` is pressed at fret ``n``."""
        x = self.press_x(n)
        y = self.string_y(s, x)
        z = np.full(np.broadcast(x, y).shape, self.string_height_mm)
        return np.stack(np.broadcast_arrays(x, y, z), axis=-1)

    def half_width(self, x):
        """Half the fretboard width (mm) at ``x``."""
        frac = np.asarray(x, dtype=float) / self.fret_x(self.n_frets)
        return 0.5 * (self.width_nut_mm + frac * (self.width_body_mm - self.width_nut_mm))

    def depth_inside_board_mm(self, points_mm) -> np.ndarray:
        """How deep each point lies inside the board, mm (0 where it does not): over the
        fretboard (nut to last fret, within :meth:`half_width`) and more than
        :data:`BOARD_BELOW_STRINGS_MM` below the string plane. A finger joint there is in the
        wood or through the neck (the energy has no clearance term); the thumb, behind the
        neck, is not a finger joint.

        Parameters
        ----------
        points_mm : array_like, shape (..., 3)
            Neck-frame points (x along the neck from the nut, y across, z out of the board), mm.
        """
        p = np.asarray(points_mm, float)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        over = (x > 0) & (x < float(self.fret_x(self.n_frets))) & (np.abs(y) < self.half_width(x))
        depth = (self.string_height_mm - BOARD_BELOW_STRINGS_MM) - z
        return np.where(over & (depth > 0), depth, 0.0)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "NeckGeometry":
        return cls(**d)
