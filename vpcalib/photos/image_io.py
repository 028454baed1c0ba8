"""Reading photos: the one image reader of every stage, and which files count as photos.

:func:`read_image` returns 8-bit BGR (or grey) pixels the way the photo is
shown: the EXIF orientation applied, 16-bit images scaled to 8 bits, an alpha
channel dropped, a grey photo as three equal channels. OpenCV decodes what it
can (JPEG, PNG, WebP, TIFF, BMP; it applies the EXIF orientation itself);
Pillow decodes the rest (HEIC/HEIF through ``pillow-heif``, imported only for
such a file; a TIFF that OpenCV refuses) and :func:`PIL.ImageOps.exif_transpose`
orients it. A file that cannot be read raises :class:`InputError` with a
one-line reason and its fix: empty, not an image, damaged, HEIC without its
decoder. :func:`try_read_image` is the same for callers that skip such a photo.

:func:`image_exif` is the photo's EXIF (HEIC included) for
:func:`vpcalib.measure.intrinsics.exif_focal_35mm`; :func:`exif_quarter_turns` how the
photo was turned to show it upright (a camera calibrated from photos held one way is
turned with it: :meth:`vpcalib.photos.camera.Camera.rotated`).
"""
from __future__ import annotations

import functools
import unicodedata
from pathlib import Path

import numpy as np

from vpcalib.core.errors import InputError

#: Image file endings read as photos (``.heic``/``.heif``: iPhones' default format).
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".heic", ".heif", ".avif")
#: Photo files that are not read (a camera's RAW formats, GIF), so a folder can say it skipped them.
UNREAD_EXTS = {".dng": "RAW", ".cr2": "RAW", ".cr3": "RAW", ".nef": "RAW", ".arw": "RAW", ".orf": "RAW",
               ".rw2": "RAW", ".raf": "RAW", ".gif": "GIF"}
#: ``read_image`` modes.
MODES = ("color", "gray")
#: The major brands of an ISO-BMFF ``ftyp`` box that mark a HEIF (HEIC) still image.
_HEIF_BRANDS = (b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"hevm", b"hevs", b"mif1", b"msf1")
#: The EXIF tag pointing to the Exif IFD (camera settings: focal length, exposure...).
_EXIF_IFD = 0x8769
#: EXIF Orientation -> clockwise quarter turns from the pixels as stored (the sensor's) to the
#: photo as shown: 1 upright, 6 one turn, 3 two, 8 three (the mirrored 2, 4, 5, 7, which
#: cameras do not write, count as 0).
_ORIENTATION, ORIENTATION_TURNS = 0x0112, {1: 0, 6: 1, 3: 2, 8: 3}
_FIX_COPY = "copy the photo from the phone or camera again"
_FIX_FORMAT = "give the photo itself, as JPEG, PNG or HEIC"


def list_images(folder) -> list:
    """Image files in ``folder`` (sorted; by :data:`IMAGE_EXTS`, hidden files left out), or the file itself."""
    p = Path(folder)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise InputError("no such folder or file", path=str(p), fix="give a folder of photos")
    return _files_ending(p, IMAGE_EXTS)


def _files_ending(folder: Path, exts) -> list:
    """The files of ``folder`` whose ending (any case) is one of ``exts``, hidden ones left out, sorted."""
    return sorted(q for q in folder.iterdir() if q.suffix.lower() in exts and not q.name.startswith("."))


def unread_photos(folder) -> str:
    """One line naming the photo files in ``folder`` that :func:`list_images` leaves out
    (RAW, GIF), with what to do; "" where there are none (or ``folder`` is a file)."""
    p = Path(folder)
    if not p.is_dir():
        return ""
    left = [q.name for q in _files_ending(p, UNREAD_EXTS)]
    if not left:
        return ""
    kinds = sorted({UNREAD_EXTS[Path(n).suffix.lower()] for n in left})
    names = ", ".join(left[:3]) + (f" and {len(left) - 3} more" if len(left) > 3 else "")
    return (f"{len(left)} {' and '.join(kinds)} file(s) not read ({names}): export them as JPEG "
            f"(or PNG, HEIC) to measure them")


def name_key(name: str) -> str:
    """A file name as a key to match by: Unicode NFC. A name made on macOS spells ``é`` as ``e``
    plus a combining accent (NFD), the same name typed in a labels file as one character: they
    look the same and must match. A reader keys its entries by it once (:func:`by_name_key`),
    a lookup asks for ``entries.get(name_key(name))``."""
    return unicodedata.normalize("NFC", name)


def by_name_key(entries: dict) -> dict:
    """``entries`` (file name -> anything) keyed by :func:`name_key`: what a reader of
    per-photo entries returns, so that a photo's name in any Unicode normal form finds its
    entry with one lookup."""
    return {name_key(k): v for k, v in entries.items()}


def no_photos(folder, fix: str = "give the folder that holds the photos") -> InputError:
    """The error for a folder with no photo in it, naming the endings looked for."""
    sub = _photos_below(folder)
    if sub:
        fix = f"the photos are in a subfolder ({sub}): give that folder"
    return InputError(f"no photos ({', '.join(IMAGE_EXTS)}) in the folder", path=str(folder),
                      fix=unread_photos(folder) or fix)


def _photos_below(folder) -> str:
    """'NAME/ holds N photos' for the first subfolder of ``folder`` with photos ('' for none)."""
    p = Path(folder)
    if not p.is_dir():
        return ""
    for d in sorted(q for q in p.iterdir() if q.is_dir() and not q.name.startswith(".")):
        n = len(_files_ending(d, IMAGE_EXTS))
        if n:
            return f"{d.name}/ holds {n} photo(s)"
    return ""


def read_image(path, mode: str = "color") -> np.ndarray:
    """The photo's pixels, upright.

    Parameters
    ----------
    path : path
    mode : {"color", "gray"}

    Returns
    -------
    ndarray, uint8
        (H, W, 3) BGR for ``"color"``, (H, W) for ``"gray"``; H and W those of the
        photo as shown (after its EXIF orientation).

    Raises
    ------
    InputError
        When the file cannot be read; the message starts with ``unreadable image:``
        and says why (no such file, empty, not an image, damaged, HEIC without pillow-heif).
    """
    import cv2

    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    p = Path(path)
    if not p.is_file():
        raise _unreadable(p, "no such file" if not p.exists() else "not a file", "check the path")
    try:
        with open(p, "rb") as f:
            head = f.read(32)
    except OSError as e:
        raise _unreadable(p, f"cannot be opened ({e.strerror or type(e).__name__})",
                          "check the file's permissions") from None
    if not head:
        raise _unreadable(p, "the file is empty (0 bytes), as an interrupted copy or sync leaves it", _FIX_COPY)
    kind = _sniff(head)
    if kind == "JPEG" and _jpeg_truncated(p):
        # OpenCV would decode the part there is and fill the rest with grey, with a line on stderr
        raise _unreadable(p, "the JPEG file is truncated (its end is missing), as an interrupted copy or "
                          "sync leaves it", _FIX_COPY)
    if kind != "HEIC":
        img = cv2.imread(str(p), cv2.IMREAD_COLOR if mode == "color" else cv2.IMREAD_GRAYSCALE)
        if img is not None:
            return img
    elif not _heif_opener():
        raise _unreadable(p, "a HEIC/HEIF photo, and its decoder (the pillow-heif package) is not installed",
                          "pip install pillow-heif, or export the photo as JPEG (iPhone: Settings > "
                          "Camera > Formats > Most Compatible)")
    return _pil_read(p, mode, kind)


def try_read_image(path, mode: str = "color") -> tuple:
    """(pixels, "") as :func:`read_image`, or (None, reason) for a file it cannot read.

    The reason is one line without the path (``unreadable image: ... (fix: ...)``),
    for the callers that skip such a photo and name it themselves.
    """
    try:
        return read_image(path, mode), ""
    except InputError as e:
        return None, e.message + (f" (fix: {e.fix})" if e.fix else "")


def image_exif(path) -> dict:
    """The photo's EXIF tags (JPEG, HEIC, TIFF, WebP, PNG): {tag number: value}, the main
    IFD's and the Exif IFD's (``FocalLengthIn35mmFilm`` 0xA405...) in one; empty where it has
    none or the file cannot be opened. Read once per file version (path, size, modification
    time): a photo's orientation, focal length and image size are asked for by several steps."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return {}
    return dict(_exif_of(str(p.resolve()), st.st_size, st.st_mtime_ns))


@functools.lru_cache(maxsize=256)
def _exif_of(path: str, size: int, mtime_ns: int) -> dict:
    # size and mtime only key the cache: an edited photo is read again
    from PIL import Image

    p = Path(path)
    try:
        with open(p, "rb") as f:
            if _sniff(f.read(32)) == "HEIC" and not _heif_opener():
                return {}
        with Image.open(p) as im:
            if im.format == "PNG" and "exif" not in im.info:
                # none before the pixels: Pillow would decode them all looking for one after
                return {}
            exif = im.getexif()
            # read while the file is open: Pillow reads a TIFF's Exif IFD from it on demand
            tags = {**exif, **exif.get_ifd(_EXIF_IFD)}
            if im.info.get("original_orientation"):
                # pillow-heif turns a HEIC upright as it opens it and sets Orientation to 1;
                # the camera's own value is kept there
                tags[_ORIENTATION] = int(im.info["original_orientation"])
            return tags
    except (OSError, ValueError, SyntaxError):
        return {}


def exif_quarter_turns(path) -> int:
    """Clockwise quarter turns (0-3) from the photo's stored pixels to the photo as
    :func:`read_image` returns it: its EXIF orientation (0 without one)."""
    try:
        return ORIENTATION_TURNS.get(int(image_exif(path).get(_ORIENTATION, 1)), 0)
    except (TypeError, ValueError):
        return 0


def _sniff(head: bytes) -> str:
    """The format its first bytes say a file holds ("" for none known)."""
    if head.startswith(b"\xff\xd8"):
        return "JPEG"
    if head.startswith(b"\x89PNG"):
        return "PNG"
    if head.startswith(b"RIFF") and head[8:12] == b"WEBP":
        return "WebP"
    if head.startswith((b"II*\x00", b"MM\x00*")):
        return "TIFF"
    if head.startswith(b"BM"):
        return "BMP"
    if head.startswith(b"GIF8"):
        return "GIF"
    if head[4:8] == b"ftyp" and head[8:12] in _HEIF_BRANDS:
        return "HEIC"
    if head[4:8] == b"ftyp" and head[8:12] in (b"avif", b"avis"):
        return "AVIF"
    return ""


@functools.cache
def _heif_opener() -> bool:
    """Pillow's HEIF opener registered (once); False without pillow-heif."""
    try:
        import pillow_heif
    except ImportError:
        return False
    pillow_heif.register_heif_opener()
    return True


def _pil_read(p: Path, mode: str, kind: str) -> np.ndarray:
    """Pillow's decoding of what OpenCV could not read, upright, as :func:`read_image` returns it."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    try:
        with Image.open(p) as im:
            im = ImageOps.exif_transpose(im)
            if im.mode.startswith("I"):
                # 16-bit (or 32-bit integer) grey: its top 8 bits, as OpenCV scales 16-bit images
                g = (np.clip(np.asarray(im, np.int64), 0, 65535) >> 8).astype(np.uint8)
                return g if mode == "gray" else np.repeat(g[:, :, None], 3, axis=2)
            if mode == "gray":
                return np.ascontiguousarray(np.asarray(im.convert("L")))
            return np.ascontiguousarray(np.asarray(im.convert("RGB"))[:, :, ::-1])
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        if kind:
            # Pillow's "cannot identify image file '<path>'" says no more than this line does
            why = "" if isinstance(e, UnidentifiedImageError) or not str(e) else f" ({str(e).splitlines()[0]})"
            raise _unreadable(p, f"a damaged or truncated {kind} file{why}", _FIX_COPY) from None
        what = "it holds text" if _is_text(p) else "its content is none of JPEG, PNG, WebP, TIFF, BMP, HEIC"
        raise _unreadable(p, f"not an image file ({what})", _FIX_FORMAT) from None


def _jpeg_truncated(p: Path) -> bool:
    """Whether a JPEG file stops inside its image data: no end-of-image marker after its first
    scan. The marker segments before the scan are walked by their lengths, so the end marker of
    an embedded EXIF thumbnail does not count; data after the end (a phone's motion-photo video)
    is not a truncation. A file cut before its scan is left to the decoders ("damaged")."""
    data = p.read_bytes()
    i = 2                                            # after SOI
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return False                             # not a marker: the decoders say what is wrong
        marker = data[i + 1]
        if marker == 0xFF:                           # fill byte
            i += 1
        elif marker == 0xDA:                         # the first scan: the image data follow
            # in entropy-coded data a 0xFF byte is stuffed (FF 00), so FF D9 is the real end
            return data.find(b"\xff\xd9", i) < 0
        elif marker == 0xD9:
            return False                             # an end before any scan: no image to cut
        elif marker == 0x01 or 0xD0 <= marker <= 0xD7:
            i += 2                                   # markers without a length
        else:
            i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return False


def is_greyscale(image: np.ndarray, tol: int = 4) -> bool:
    """Whether a photo holds no colour: one channel, or three that agree within ``tol`` levels.

    Parameters
    ----------
    image : ndarray, (H, W) or (H, W, 3) uint8
    tol : int
        The largest spread between channels still called grey, for 99.5 % of the
        pixels (a grey photo saved as colour JPEG keeps a little chroma noise).
    """
    if image.ndim == 2 or image.shape[2] == 1:
        return True
    step = max(1, int(np.sqrt(image.shape[0] * image.shape[1] / 40000)))  # ~40k pixels suffice
    px = image[::step, ::step, :3].astype(np.int16)
    spread = px.max(axis=2) - px.min(axis=2)
    return float(np.percentile(spread, 99.5)) <= tol


def _is_text(p: Path) -> bool:
    """Whether the file's first KiB is UTF-8 text (a note, an HTML page saved under a photo's name)."""
    with open(p, "rb") as f:
        head = f.read(1024)
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        # a character cut at the end of the KiB is still text
        return e.start >= len(head) - 3 and b"\x00" not in head
    return b"\x00" not in head


def _unreadable(p: Path, why: str, fix: str) -> InputError:
    return InputError(f"unreadable image: {why}", path=str(p), fix=fix)
