"""neck.json: the neck poses of a set of photos, written and read back.

``vpcalib camera --neck`` (ArUco strips) and ``vpcalib camera --points``
(marked frets and strings) write one entry per photo in the ``neck_points``
format (data_schema/neck_points.schema.json): the pose where the camera is
known, else the image-to-neck homography; ``vpcalib measure --neck-file``
reads the poses back.
"""
from __future__ import annotations

from pathlib import Path

from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json
from vpcalib.core.neck import NeckGeometry
from vpcalib.photos.image_io import name_key, try_read_image
from vpcalib.photos.neck_csv import is_csv_folder, read_csv_folder
from vpcalib.photos.neck_lines import refine_with_strings
from vpcalib.photos.neck_pose import NeckPoseResult, register_points, registration_from_json


def neck_document(results, camera, neck) -> dict:
    """The neck.json document of per-photo result rows (dicts: image, ok, method, ...)."""
    photos = []
    for r in results:
        d = {"image": r["image"], "status": "ok" if r["ok"] else "failed", "method": r["method"]}
        for k in ("pose", "rms_px", "marker_ids", "homography_img_to_neck", "points", "camera_estimated",
                  "model", "image_size"):
            if r.get(k) is not None:
                d[k] = r[k]
        if r.get("message"):
            d["message"] = r["message"]
        photos.append(d)
    doc = {"format": "vpcalib.neck_points", "version": 1, "neck": neck.to_json(), "photos": photos}
    if camera is not None:
        doc["camera"] = camera.to_json()
    return doc


def _read_gray(photo: dict, base):
    """The photo as a grey image, or None when it cannot be read."""
    p = Path(photo["image"])
    p = p if p.is_absolute() else Path(base) / p
    return try_read_image(p, "gray")[0]


def _size_and_image(photo: dict, base) -> tuple:
    """(the photo's (width, height) or None, its grey image or None): the size from its entry,
    else from the image file, decoded here and returned so that the refinement needs not
    decode it again (None for both where it cannot be read: a free homography)."""
    if "image_size" in photo:
        return tuple(photo["image_size"]), None
    img = _read_gray(photo, base)
    return (None, None) if img is None else ((img.shape[1], img.shape[0]), img)


def read_points_source(path: str) -> tuple:
    """(neck_points document, folder the images are relative to) from a JSON file or a CSV folder."""
    from pathlib import Path

    if Path(path).is_dir():
        if not is_csv_folder(path):
            raise InputError("folder has no *_frets.csv (CSV layout) files", path=path,
                             fix="give a neck_points JSON file or a folder with imageN_frets.csv files")
        doc = read_csv_folder(path)
        return {k: v for k, v in doc.items() if not k.startswith("_")}, Path(path)
    doc = read_json(path, "neck_points")
    if doc["format"] != "vpcalib.neck_points":
        raise InputError("not a marked-points file", path=path, field="$.format",
                         fix="format must be 'vpcalib.neck_points'")
    return doc, Path(path).parent




def register_marked_photos(doc: dict, base, neck: NeckGeometry, camera=None, *, model: str = "auto",
                           refine: bool = True, on_photo=None) -> list:
    """Register every photo of a marked-points document.

    Parameters
    ----------
    doc : dict
        A ``neck_points`` document (or the CSV layout read by :func:`read_points_source`).
    base : path
        The folder the photos' file names are relative to.
    neck : NeckGeometry
    camera : Camera, optional
        A pose where known; without one a homography (``model``: ``"auto"``,
        ``"homography"`` or ``"focal"``, see :func:`register_points`).
    refine : bool
        Without a camera, refit the registration to the strings seen in the photo.
    on_photo : callable(image, registration or None, message), optional
        Called per photo (progress; a refused photo has ``None``).

    Returns
    -------
    list of dict
        Rows for :func:`neck_document`, one per photo, refused ones ``ok`` False.

    Raises
    ------
    InputError
        When the document has one photo and it is refused (its reason).
    """
    base = Path(base)
    rows = []
    for k, ph in enumerate(doc["photos"]):
        pts = ph.get("points", [])
        # the photo decoded at most once, for its size (where its entry has none) and the refinement
        size, img = _size_and_image(ph, base) if camera is None else (None, None)
        try:
            reg = register_points(pts, neck, camera, image_size=size, model=model, where=f"$.photos[{k}].points")
        except InputError as e:
            if len(doc["photos"]) == 1:
                raise
            if on_photo:
                on_photo(ph["image"], None, e.message)
            rows.append({"image": ph["image"], "ok": False, "method": "points", "message": e.message,
                         "points": pts})
            continue
        if refine and camera is None:
            if img is None and "image_size" in ph:      # (else it could not be read for its size)
                img = _read_gray(ph, base)
            if img is not None:
                reg = refine_with_strings(img, reg, neck, reg.extra["points"])
        note = "; ".join(m for m in (ph.get("message", ""), reg.extra.get("note", "")) if m)
        rows.append({"image": ph["image"], "ok": True, "method": "points", "points": pts,
                     "pose": reg.pose.to_json() if reg.pose else None, "rms_px": reg.rms_px,
                     "homography_img_to_neck": reg.H_img_to_neck.tolist(), "message": note,
                     "model": reg.extra["model"], "image_size": list(size) if size else None,
                     "camera_estimated": bool(reg.extra.get("camera_estimated", False))})
        if on_photo:
            on_photo(ph["image"], reg, note)
    return rows


def read_neck_file(path, camera) -> dict:
    """{image name: NeckPoseResult} of the posed photos of a neck.json (none without one), keyed
    by :func:`~vpcalib.photos.image_io.name_key` (look a photo up by ``name_key(name)``)."""
    if not path:
        return {}
    doc = read_json(path, "neck_points")
    out = {}
    for ph in doc.get("photos", []):
        name = Path(ph["image"]).name
        if ph.get("status", "ok") != "ok" or not ph.get("pose") or ph.get("camera_estimated"):
            out[name_key(name)] = NeckPoseResult(False, None, None, message=ph.get("message", "no neck pose in " + str(path)))
            continue
        reg = registration_from_json(ph, camera)
        out[name_key(name)] = NeckPoseResult(True, reg.pose, reg.rms_px, tuple(ph.get("marker_ids", ())),
                                   ph.get("method", "points"), image=name)
    return out
