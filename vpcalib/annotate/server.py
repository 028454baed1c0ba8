"""The annotation web server: a JSON API and the page's static files (Starlette + uvicorn).

Bound to 127.0.0.1 only. Routes:

* ``GET /``                      the page (``static/index.html``)
* ``GET /static/<file>``         the package's static files, nothing else
* ``GET /api/session``           the folder's photos and their state
* ``GET /api/chords``            chord ids of the library (autocomplete)
* ``GET /api/image/<index>``     photo ``index`` of the folder (by index: no path from the page)
* ``POST /api/fit``              ``{name, xy_px, vis, neck_points, chord}`` -> the fitted overlay
* ``POST /api/save``             ``{edits: {name: edit}}`` -> files written
* ``POST /api/fresh``            move a corrupt annotations.json aside, pre-fill again

The fit runs in a worker thread, so the server keeps answering while it runs.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vpcalib.annotate.session import Session
from vpcalib.core.errors import InputError

STATIC_DIR = Path(__file__).resolve().parent / "static"
HOST = "127.0.0.1"
_BROWSER_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}


def make_app(session: Session, live):
    """The Starlette app for ``session`` with the live fit ``live`` (:class:`vpcalib.annotate.fit.LiveFit`)."""
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    def error(e: Exception, status: int = 400):
        msg = e.one_line() if isinstance(e, InputError) else str(e)
        return JSONResponse({"error": msg}, status_code=status)

    async def index(request):
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def get_session(request):
        return JSONResponse(session.to_json())

    async def chords(request):
        return JSONResponse({"chords": live.chord_ids()})

    async def image(request):
        try:
            path = session.image_path(int(request.path_params["index"]))
        except (IndexError, ValueError):
            return JSONResponse({"error": "no such photo"}, status_code=404)
        kind = _BROWSER_TYPES.get(path.suffix.lower())
        if kind:
            return FileResponse(path, media_type=kind)
        # .tif / .bmp: browsers do not show them; send a PNG copy
        import cv2

        img = session.image(path.name)
        if img is None:
            return JSONResponse({"error": "unreadable image"}, status_code=404)
        ok, buf = cv2.imencode(".png", img)
        return Response(buf.tobytes(), media_type="image/png")

    async def body(request) -> dict:
        try:
            doc = await request.json()
        except ValueError:
            raise InputError("request body is not JSON") from None
        if not isinstance(doc, dict):
            raise InputError("request body must be a JSON object")
        return doc

    async def fit(request):
        try:
            doc = await body(request)
            name = str(doc.get("name", ""))
            ph = session.update(name, {k: doc[k] for k in ("xy_px", "vis", "chord", "neck_points") if k in doc})
            xy, w = ph.arrays()
            out = await run_in_threadpool(live.fit, name, xy, w, ph.neck_points, ph.chord)
        except InputError as e:
            return error(e)
        except StopIteration:
            return JSONResponse({"error": "no such photo"}, status_code=404)
        return JSONResponse(_plain(out))

    async def save(request):
        try:
            doc = await body(request)
            edits = doc.get("edits", {})
            if not isinstance(edits, dict):
                raise InputError("edits must be an object {photo name: edit}", field="edits")
            written = await run_in_threadpool(session.save, edits)
        except InputError as e:
            return error(e, 409 if "not saved" in str(e) else 400)
        return JSONResponse({"written": written})

    async def fresh(request):
        aside = await run_in_threadpool(session.start_fresh)
        return JSONResponse({"moved_to": aside, "session": session.to_json()})

    routes = [Route("/", index), Route("/api/session", get_session), Route("/api/chords", chords),
              Route("/api/image/{index}", image), Route("/api/fit", fit, methods=["POST"]),
              Route("/api/save", save, methods=["POST"]), Route("/api/fresh", fresh, methods=["POST"]),
              Mount("/static", StaticFiles(directory=STATIC_DIR), name="static")]
    return Starlette(routes=routes)


def _plain(obj):
    """JSON-safe copy: numpy to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def make_server(app, port: int = 8765):
    """A uvicorn server for ``app`` on 127.0.0.1:``port`` (0: any free port); call ``.run()``."""
    import uvicorn

    config = uvicorn.Config(app, host=HOST, port=int(port), log_level="warning", access_log=False)
    return uvicorn.Server(config)
