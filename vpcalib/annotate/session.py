"""An annotation session: one photo folder, its landmarks, neck points and chord labels.

Loading pre-fills each photo's 21 landmarks from the first source that has
them (:data:`DEFAULT_SOURCES`: the folder's saved annotations, then the
coloured markers; a detector can be put in front by passing ``sources``).
Saving writes the folder's own formats, each atomically and with the
previous version kept as ``<name>.bak``:

* ``annotations.json``  COCO keypoints (``data_schema/annotations.schema.json``)
* ``labels.csv``        ``image,chord`` (``labels.json`` ``{image: chord}`` where the folder's
                        labels came from that file)
* ``neck_points.json``  marked neck points (``data_schema/neck_points.schema.json``)

Nothing else in the folder is written. Pixel coordinates are OpenCV (x, y):
x right, y down, the centre of the top-left pixel at (0, 0).
"""
from __future__ import annotations

import csv
import fcntl
import hashlib
import io
import json
import shutil
import tempfile
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpcalib.core.errors import InputError
from vpcalib.core.io import atomic_write_bytes, validate, write_json
from vpcalib.measure import read_labels
from vpcalib.measure.folder import (
    CLEAR_MARKER_LANDMARKS,
    LABEL_FILES,
    NECK_POINTS_FILE,
    label_for,
    read_annotation_set,
    read_neck_points,
)
from vpcalib.photos.image_io import list_images, name_key, no_photos, try_read_image
from vpcalib.photos.landmarks import HIDDEN_WEIGHT, N_LANDMARKS, detect_markers, write_coco

ANNOTATIONS = "annotations.json"
LABELS = LABEL_FILES[0]                # labels.csv, unless the folder's labels are in labels.json
NECK_POINTS = NECK_POINTS_FILE
#: COCO visibility: 0 missing (not labelled), 1 labelled but hidden, 2 visible.
MISSING, HIDDEN, VISIBLE = 0, 1, 2


@dataclass
class PhotoState:
    """One photo's editable state.

    Attributes
    ----------
    name : str
        File name in the folder.
    size : (int, int) or None
        (width, height) px; None when the image cannot be read.
    xy_px : list of [x, y] or None, length 21
        OpenCV px; None where missing.
    vis : list of int, length 21
        COCO visibility per landmark (0, 1, 2).
    source : str
        Where the landmarks came from (``annotations.json``, ``markers``, ``none``...).
    chord : str
        The chord label ('' for none).
    neck_points : list of dict
        Marked neck points (neck_points schema ``point``).
    error : str
        Why the photo cannot be annotated ('' when it can).
    warning : str
        A pre-fill source that failed for this photo (e.g. a bad annotation): the next
        source filled it in, and saving replaces the bad entry (the old file kept as .bak).
    """

    name: str
    size: tuple | None = None
    xy_px: list = field(default_factory=lambda: [None] * N_LANDMARKS)
    vis: list = field(default_factory=lambda: [MISSING] * N_LANDMARKS)
    source: str = "none"
    chord: str = ""
    neck_points: list = field(default_factory=list)
    error: str = ""
    warning: str = ""
    edited: bool = False

    def to_json(self) -> dict:
        return {"name": self.name, "size": list(self.size) if self.size else None, "xy_px": self.xy_px,
                "vis": self.vis, "source": self.source, "chord": self.chord,
                "neck_points": self.neck_points, "error": self.error, "warning": self.warning}

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(xy_px (21, 2) float64 with NaN where missing, fit weight (21,) float64)."""
        xy = np.array([p if p is not None else (np.nan, np.nan) for p in self.xy_px], float)
        v = np.asarray(self.vis)
        w = np.where(v >= VISIBLE, 1.0, np.where(v >= HIDDEN, HIDDEN_WEIGHT, 0.0))
        w = np.where(np.all(np.isfinite(xy), axis=1), w, 0.0)
        return xy, w


def annotations_source(folder: Path):
    """A pre-fill source: the folder's ``annotations.json`` (raises InputError when corrupt); a
    photo finds its entry by :func:`~vpcalib.photos.image_io.name_key`, as in ``vpcalib measure``."""
    path = folder / ANNOTATIONS
    sets = read_annotation_set(path) if path.exists() else None

    def source(name: str, image_bgr):
        if sets is None:
            return None
        key = name_key(name)
        if key in sets.errors:
            raise InputError(sets.errors[key])        # the message names the file already
        return sets.points.get(key)
    source.label = ANNOTATIONS
    return source


def markers_source(folder: Path, min_present: int = 1):
    """A pre-fill source: the coloured landmark markers (None where fewer than
    ``min_present`` markers are seen)."""

    def source(name: str, image_bgr):
        lm = detect_markers(image_bgr)
        return lm if lm.n_present >= max(min_present, 1) else None
    source.label = "markers"
    return source


def marker_set_source(folder: Path):
    """:func:`markers_source` that counts only a clearly marked hand (as ``vpcalib
    measure``'s ``auto`` does: :data:`vpcalib.measure.folder.CLEAR_MARKER_LANDMARKS`),
    so that stray blobs of marker colours on a real photo leave it to the next source."""
    return markers_source(folder, CLEAR_MARKER_LANDMARKS)


def detection_source(detect, label: str = "detector"):
    """A pre-fill source factory over a hand detector.

    ``detect(image_bgr)`` returns an object with ``.landmarks``
    (:class:`vpcalib.photos.landmarks.Landmarks2D`) or None, e.g.
    ``functools.partial(vpcalib.photos.detector.detect_fretting_hand, detector=...)``;
    put it in ``sources`` before :func:`markers_source`. A point the detector places outside
    the photo (a wrist below its edge) is left missing, for the user to place.
    """

    def factory(folder: Path):
        def source(name: str, image_bgr):
            found = detect(image_bgr)
            h, w = np.shape(image_bgr)[:2]
            return None if found is None else found.landmarks.clipped_to((w, h))
        source.label = label
        return source
    return factory


#: Pre-fill sources, best first: factories ``folder -> source(name, image_bgr)``
#: returning a :class:`vpcalib.photos.landmarks.Landmarks2D` or None.
DEFAULT_SOURCES = (annotations_source, markers_source)


def _lock_path(folder: Path) -> Path:
    key = hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"vpcalib-annotate-{key}.lock"


class Session:
    """A folder being annotated. Thread-safe: the server calls it from many requests.

    Parameters
    ----------
    folder : path
    sources : sequence of factories, optional
        Pre-fill sources, best first (default :data:`DEFAULT_SOURCES`).

    Attributes
    ----------
    photos : list of PhotoState
    load_error : str
        Non-empty when ``annotations.json`` is corrupt: saving is refused
        until :meth:`start_fresh` moves it aside.
    """

    def __init__(self, folder, sources=DEFAULT_SOURCES):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("no such folder", path=str(self.folder), fix="give the folder of chord photos")
        paths = list_images(self.folder)
        if not paths:
            raise no_photos(self.folder, fix="give the folder that holds the chord photos")
        self._lock = threading.Lock()
        self.load_error = ""
        self.paths = {p.name: p for p in paths}
        self.photos = [PhotoState(p.name) for p in paths]
        self._images = {}
        for ph in self.photos:
            img, why = try_read_image(self.paths[ph.name])
            if img is None:
                ph.error = f"{ph.name}: {why}"
                continue
            self._images[ph.name] = img
            ph.size = (int(img.shape[1]), int(img.shape[0]))
        #: the chord labels are saved to the file they were read from (labels.json where that is
        #: the folder's only one), so that a save never adds a second, disagreeing label file
        self.labels_file = LABELS
        #: non-empty when the folder's labels cannot be read (two files that disagree, a photo
        #: labelled twice): saving is refused with it, annotations.json is not in question
        self.labels_error = ""
        try:
            labels, src = read_labels(self.folder, None)
            if src and Path(src).parent == self.folder and Path(src).name in LABEL_FILES:
                self.labels_file = Path(src).name
        except InputError as e:
            labels = {}
            self.labels_error = e.one_line()
        for ph in self.photos:
            ph.chord = label_for(labels, ph.name)
        self._read_neck_points()
        self._prefill(sources)

    # ------------------------------------------------------------------ loading

    def _prefill(self, factories, skip=()):
        srcs = []
        for make in factories:
            try:
                srcs.append(make(self.folder))
            except InputError as e:
                if make is annotations_source or getattr(make, "label", "") == ANNOTATIONS:
                    self.load_error = e.one_line()
                else:
                    raise
        srcs = [s for s in srcs if getattr(s, "label", "") not in skip]
        for ph in self.photos:
            if ph.error:
                continue
            for s in srcs:
                try:
                    lm = s(ph.name, self._images[ph.name])
                except InputError as e:
                    ph.warning = e.one_line()
                    continue
                if lm is None:
                    continue
                xy = np.asarray(lm.xy_px, float)
                vis = np.where(lm.weight >= 1.0 - 1e-9, VISIBLE, np.where(lm.weight > 0, HIDDEN, MISSING))
                if getattr(s, "label", "") == "markers":
                    vis = np.where(lm.weight > 0, VISIBLE, MISSING)   # a seen marker is visible
                ph.xy_px = [None if not vis[i] else [float(xy[i, 0]), float(xy[i, 1])] for i in range(N_LANDMARKS)]
                ph.vis = [int(v) for v in vis]
                ph.source = getattr(s, "label", "source")
                break

    def _read_neck_points(self):
        # measure's reader (one reader for the file): its entries keyed by name_key, so a name
        # in another Unicode normal form (made on macOS, typed elsewhere) finds its points
        try:
            by = read_neck_points(self.folder)
        except InputError as e:
            self.load_error = self.load_error or e.one_line()
            return
        for ph in self.photos:
            ph.neck_points = list(by.get(name_key(ph.name), []))

    def start_fresh(self) -> str:
        """Move a corrupt ``annotations.json`` aside (``annotations.json.corrupt-<time>``) and
        pre-fill again from the other sources. Returns the new name of the file."""
        with self._lock, self._folder_lock():
            path = self.folder / ANNOTATIONS
            aside = ""
            if path.exists():
                aside = str(path.with_name(f"{ANNOTATIONS}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}"))
                path.rename(aside)
            self.load_error = ""
            for ph in self.photos:
                if ph.error and ph.size is not None:
                    ph.error = ""
            self._prefill([f for f in DEFAULT_SOURCES if f is not annotations_source])
            return aside

    def image_path(self, index: int) -> Path:
        """Path of photo ``index`` (IndexError outside the folder's photos)."""
        if not 0 <= index < len(self.photos):
            raise IndexError(index)
        return self.paths[self.photos[index].name]

    def image(self, name: str):
        return self._images.get(name)

    def to_json(self) -> dict:
        with self._lock:
            return {"folder": str(self.folder), "load_error": self.load_error, "labels_error": self.labels_error,
                    "photos": [ph.to_json() for ph in self.photos]}

    # ------------------------------------------------------------------ editing and saving

    def update(self, name: str, edit: dict) -> PhotoState:
        """Apply one photo's edit ``{xy_px?, vis?, chord?, neck_points?}`` (validated)."""
        with self._lock:
            return self._update(name, edit)

    def _update(self, name: str, edit: dict) -> PhotoState:
        ph = next((p for p in self.photos if p.name == name), None)
        if ph is None:
            raise InputError(f"no photo {name!r} in the folder", field="name")
        if ph.error:
            raise InputError(ph.error, field="name")
        if "xy_px" in edit or "vis" in edit:
            xy = edit.get("xy_px", ph.xy_px)
            vis = edit.get("vis", ph.vis)
            if len(xy) != N_LANDMARKS or len(vis) != N_LANDMARKS:
                raise InputError("xy_px and vis need 21 entries each", field="xy_px")
            out_xy, out_v = [], []
            for p, v in zip(xy, vis):
                v = int(v)
                if v not in (MISSING, HIDDEN, VISIBLE):
                    raise InputError(f"visibility {v} is not 0, 1 or 2", field="vis")
                if v and (p is None or len(p) != 2 or not all(np.isfinite(float(c)) for c in p)):
                    raise InputError("a visible or hidden landmark needs a finite [x, y]", field="xy_px")
                out_xy.append([float(p[0]), float(p[1])] if v else None)
                out_v.append(v)
            if (out_xy, out_v) != (ph.xy_px, ph.vis):
                ph.xy_px, ph.vis, ph.edited = out_xy, out_v, True
                ph.source = "edited"
        if "chord" in edit:
            c = str(edit["chord"] or "").strip()
            if "," in c or "\n" in c:
                raise InputError(f"chord label {c!r} has a comma or a line break", field="chord")
            ph.edited = ph.edited or c != ph.chord
            ph.chord = c
        if "neck_points" in edit:
            pts = list(edit["neck_points"] or [])
            validate({"format": "vpcalib.neck_points", "version": 1, "photos": [{"image": name, "points": pts}]},
                     "neck_points", path="<edit>")
            ph.neck_points = pts
        return ph

    @contextmanager
    def _folder_lock(self):
        # another server (or tab of another server) on the same folder waits here
        with open(_lock_path(self.folder), "w") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def save(self, edits: dict | None = None) -> list[str]:
        """Apply ``edits`` ``{photo name: edit}`` and write the three files (each atomic,
        the previous version kept as ``<name>.bak``). Returns the paths written.

        Raises
        ------
        InputError
            While a corrupt ``annotations.json`` has not been moved aside, or for a bad edit.
        """
        with self._lock, self._folder_lock():
            if self.labels_error:
                raise InputError(f"not saved: {self.labels_error}", path=str(self.folder),
                                 fix="repair or remove the label file it names, then open the folder again")
            if self.load_error:
                raise InputError(f"not saved: {self.load_error}", path=str(self.folder / ANNOTATIONS),
                                 fix="start fresh (the corrupt file is kept aside) or repair the file")
            for name, edit in (edits or {}).items():
                self._update(name, edit)
            return self._write()

    def _write(self) -> list[str]:
        points, sizes = {}, {}
        for ph in self.photos:
            if ph.error or (not ph.edited and not any(ph.vis)):
                continue
            xy, _ = ph.arrays()
            points[ph.name] = (xy, np.asarray(ph.vis, int))
            sizes[ph.name] = ph.size
        written = []
        # each file is validated before anything is replaced
        chords = {ph.name: ph.chord for ph in self.photos if ph.chord}
        if self.labels_file.endswith(".json"):
            labels_bytes = (json.dumps(chords, indent=1, ensure_ascii=False) + "\n").encode()
        else:
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(["image", "chord"])
            w.writerows(chords.items())
            labels_bytes = buf.getvalue().encode()
        neck_doc = {"format": "vpcalib.neck_points", "version": 1,
                    "photos": [{"image": ph.name, "points": ph.neck_points, "image_size": list(ph.size)}
                               for ph in self.photos if ph.neck_points and ph.size]}
        validate(neck_doc, "neck_points", path=NECK_POINTS)
        targets = [(ANNOTATIONS, lambda p: write_coco(p, points, sizes)),
                   (self.labels_file, lambda p: atomic_write_bytes(p, labels_bytes)),
                   (NECK_POINTS, lambda p: write_json(p, neck_doc, "neck_points"))]
        for name, write in targets:
            path = self.folder / name
            if name == NECK_POINTS and not neck_doc["photos"] and not path.exists():
                continue
            if path.exists():
                _backup(path)
            write(path)
            written.append(str(path))
        return written


def _backup(path: Path) -> None:
    """Copy ``path`` to ``path.bak`` atomically (the previous version)."""
    bak = path.with_name(path.name + ".bak")
    tmp = tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{bak.name}.", suffix=".tmp", delete=False)
    tmp.close()
    try:
        shutil.copy2(path, tmp.name)
        Path(tmp.name).replace(bak)
    except BaseException:
        Path(tmp.name).unlink(missing_ok=True)
        raise
