"""ChArUco board specs and printable outputs (board and neck-marker strip).

A board spec (``data_schema/board.schema.json``) is a small JSON file::

    {"format": "vpcalib.board", "version": 1,        # both optional
     "squares_x": 9, "squares_y": 6, "square_mm": 25.0, "marker_mm": 18.0,
     "dictionary": "DICT_5X5_100", "legacy": false}

or an inline string ``"9x6:25:18:DICT_5X5_100"`` (append ``:legacy`` for boards
made with OpenCV < 4.6, whose top-left square holds a marker when squares_y is
even), or ``"default"`` (the spec above). ``squares_x`` counts squares along
the board's width, ``squares_y`` along its height; the square and marker sizes
are the printed sizes in mm (measure them on your print).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.io import atomic_write_bytes, read_json, write_json
from vpcalib.photos.aruco import aruco_dictionary
from vpcalib.photos.neck_pose import NeckMarkerLayout, strip_images

#: Largest board accepted: squares a side, and square side (mm).
MAX_SQUARES = 40
MAX_SQUARE_MM = 200.0
#: Largest printable image a side, pixels (a 1 m board at 500 dpi).
MAX_PRINT_PX = 20_000


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board.

    Attributes
    ----------
    squares_x, squares_y : int
        Chessboard squares along width and height.
    square_mm, marker_mm : float
        Printed square side and ArUco marker side, mm (marker < square).
    dictionary : str
        OpenCV ArUco dictionary name.
    legacy : bool
        Pre-4.6 OpenCV pattern (see module doc).
    """

    squares_x: int = 9
    squares_y: int = 6
    square_mm: float = 25.0
    marker_mm: float = 18.0
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self):
        if self.squares_x < 2 or self.squares_y < 2:
            raise InputError("a ChArUco board needs at least 2x2 squares", field="squares_x/squares_y")
        if self.squares_x > MAX_SQUARES or self.squares_y > MAX_SQUARES:
            raise InputError(f"{self.squares_x}x{self.squares_y} squares; at most {MAX_SQUARES} a side",
                             field="squares_x/squares_y", fix="a board of e.g. 9x6 squares")
        if not all(math.isfinite(v) for v in (self.square_mm, self.marker_mm)):
            raise InputError("square_mm and marker_mm must be finite numbers", field="square_mm/marker_mm")
        if not self.square_mm <= MAX_SQUARE_MM:
            raise InputError(f"square_mm {self.square_mm:g} is larger than {MAX_SQUARE_MM:g} mm",
                             field="square_mm", fix="give the printed square side in mm, e.g. 25")
        if not 0 < self.marker_mm < self.square_mm:
            raise InputError(f"marker_mm ({self.marker_mm}) must be > 0 and < square_mm ({self.square_mm})",
                             field="marker_mm")
        aruco_dictionary(self.dictionary)

    @property
    def n_corners(self) -> int:
        """Inner chessboard corners, (squares_x - 1) (squares_y - 1)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_mm(self) -> tuple:
        """(width, height) of the chessboard area, mm."""
        return self.squares_x * self.square_mm, self.squares_y * self.square_mm

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard`` (lengths in mm)."""
        import cv2

        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_mm),
                                   float(self.marker_mm), aruco_dictionary(self.dictionary))
        b.setLegacyPattern(bool(self.legacy))
        return b

    def describe(self) -> str:
        return (f"{self.squares_x}x{self.squares_y} squares of {self.square_mm:g} mm, markers "
                f"{self.marker_mm:g} mm, {self.dictionary}{', legacy' if self.legacy else ''}")

    def to_json(self) -> dict:
        return {"format": "vpcalib.board", "version": 1, **asdict(self)}


def parse_board(arg) -> BoardSpec:
    """A board spec from ``"default"``, an inline ``"SXxSY:SQ:MK:DICT[:legacy]"`` or a JSON path."""
    s = str(arg)
    if s == "default":
        return BoardSpec()
    if s.endswith(".json") or Path(s).is_file():
        p = Path(s)
        if not p.exists():
            raise InputError("board spec file not found", path=s, fix="give a board JSON or 'default'")
        d = read_json(s, "board")
        d = {k: v for k, v in d.items() if k not in ("format", "version")}
        try:
            return BoardSpec(**d)
        except InputError as e:
            raise InputError(e.message, path=s, field=f"$.{e.field}" if e.field else None,
                             fix=e.fix) from None
    parts = s.split(":")
    try:
        sx, sy = (int(v) for v in parts[0].lower().split("x"))
        sq, mk = float(parts[1]), float(parts[2])
        dic = parts[3] if len(parts) > 3 else "DICT_5X5_100"
        legacy = len(parts) > 4 and parts[4].lower() == "legacy"
        if len(parts) > 5 or (len(parts) > 4 and not legacy):
            raise ValueError
    except (ValueError, IndexError):
        raise InputError(f"cannot read board spec {s!r}", field="--board",
                         fix="use 'default', a board JSON file, or e.g. '9x6:25:18:DICT_5X5_100[:legacy]'"
                         ) from None
    return BoardSpec(sx, sy, sq, mk, dic, legacy)


def board_image(spec: BoardSpec, px_per_mm: float, margin_mm: float = 10.0) -> np.ndarray:
    """Board image (uint8 grey), chessboard plus a white margin, at ``px_per_mm``."""
    w_mm, h_mm = spec.size_mm
    w = int(round((w_mm + 2 * margin_mm) * px_per_mm))
    h = int(round((h_mm + 2 * margin_mm) * px_per_mm))
    return spec.cv_board().generateImage((w, h), marginSize=int(round(margin_mm * px_per_mm)), borderBits=1)


def _save_true_scale(path: Path, img: np.ndarray, dpi: float, caption: str) -> Path:
    """Save a grey image at true scale: PDF (page = image size) or PNG with DPI."""
    import io as _io

    from PIL import Image

    if path.suffix.lower() == ".pdf":
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        h, w = img.shape[:2]
        extra_in = 0.5  # caption band at the bottom, inches
        fig = plt.figure(figsize=(w / dpi, h / dpi + extra_in))
        ax = fig.add_axes([0, extra_in / (h / dpi + extra_in), 1, (h / dpi) / (h / dpi + extra_in)])
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_axis_off()
        fig.text(0.02, 0.25 * extra_in / (h / dpi + extra_in), caption, fontsize=6)
        buf = _io.BytesIO()
        fig.savefig(buf, format="pdf", dpi=dpi)
        plt.close(fig)
        atomic_write_bytes(path, buf.getvalue())
    else:
        buf = _io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG", dpi=(dpi, dpi))
        atomic_write_bytes(path, buf.getvalue())
    return path


def write_printables(out_dir, spec: BoardSpec | None = None, layout=None, *, dpi: float = 300.0,
                     fmt: str = "pdf") -> list:
    """Write the ChArUco board and the neck-marker strips at true scale.

    Parameters
    ----------
    out_dir : path
    spec : BoardSpec, optional (default board)
    layout : vpcalib.photos.neck_pose.NeckMarkerLayout, optional (default layout)
    dpi : float
        Resolution of the printed pixels.
    fmt : {"pdf", "png"}
        PDF pages are the printed size; PNGs carry their DPI.

    Returns
    -------
    list of Path
        Files written (board, one strip per neck side, and ``board.json`` /
        ``neck_markers.json`` describing them).
    """

    if fmt not in ("pdf", "png"):
        raise InputError(f"unknown format {fmt!r}", field="--format", fix="use pdf or png")
    out = Path(out_dir)
    spec = spec or BoardSpec()
    layout = layout or NeckMarkerLayout.default()
    ppmm = dpi / 25.4
    side_px = (max(spec.size_mm) + 20.0) * ppmm
    if not math.isfinite(side_px) or side_px > MAX_PRINT_PX:
        raise InputError(f"the board would be {side_px:.0f} px a side at {dpi:g} dpi; at most {MAX_PRINT_PX}",
                         field="--dpi", fix="a lower --dpi or a smaller board")
    out.mkdir(parents=True, exist_ok=True)
    files = [_save_true_scale(out / f"charuco_board.{fmt}", board_image(spec, ppmm), dpi,
                              f"ChArUco board: {spec.describe()}. Print at 100 % and check one square "
                              f"measures {spec.square_mm:g} mm.")]
    for name, img, caption in strip_images(layout, ppmm):
        files.append(_save_true_scale(out / f"neck_strip_{name}.{fmt}", img, dpi, caption))
    files.append(write_json(out / "board.json", spec.to_json(), "board"))
    files.append(write_json(out / "neck_markers.json", layout.to_json(), "neck_points"))
    return files
