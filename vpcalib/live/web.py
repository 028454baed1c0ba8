"""The viewer's web server: static files, a JSON config, and the live WebSocket feed.

One ``websockets`` asyncio server on 127.0.0.1 in a background thread
serves, on one port:

* ``GET /`` and ``/static/<file>``: the viewer (``vpcalib/live/static/``,
  three.js vendored there with its licence); nothing outside that folder;
* ``GET /config.json``: which source the page should read (``{"ws": "/ws"}``
  for a live bridge, ``{"frames": "/frames.json"}`` for a file) and the neck;
* ``GET /frames.json``: the frames file given to ``vpcalib view``;
* ``/ws``: a WebSocket; every message :meth:`WebServer.broadcast` gets goes
  to every client (slow clients drop frames, ``websockets.broadcast``).
"""
from __future__ import annotations

import asyncio
import json
import logging
import mimetypes
import threading
from pathlib import Path

STATIC_DIR = Path(__file__).resolve().parent / "static"
log = logging.getLogger("vpcalib.live")


class WebServer:
    """Start with :meth:`start` (raises OSError if the port is taken), stop with :meth:`close`.

    Parameters
    ----------
    host, port : str, int
        Where to listen (port 0: any free port; :attr:`port` tells which).
    config : dict
        Served as ``/config.json``.
    frames_path : path or None
        Served as ``/frames.json``.
    hello : dict or None
        Sent to each WebSocket client when it connects.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, config: dict | None = None,
                 frames_path=None, hello: dict | None = None):
        self.host, self.port = host, int(port)
        self.config = dict(config or {})
        self.frames_path = None if frames_path is None else Path(frames_path)
        self.hello = hello
        self.clients: set = set()
        self._loop = None
        self._server = None
        self._thread = None

    # -- HTTP -------------------------------------------------------------------------------------
    def _file_response(self, connection, path: str):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        def reply(status, reason, body: bytes, ctype="text/plain; charset=utf-8"):
            return Response(status, reason, Headers([("Content-Type", ctype), ("Content-Length", str(len(body))),
                                                     ("Cache-Control", "no-store")]), body)

        path = path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            f = STATIC_DIR / "index.html"
        elif path == "/config.json":
            return reply(200, "OK", json.dumps(self.config).encode(), "application/json")
        elif path == "/frames.json" and self.frames_path is not None:
            f = self.frames_path
        elif path.startswith("/static/"):
            f = (STATIC_DIR / path[len("/static/"):]).resolve()
            if STATIC_DIR not in f.parents:  # nothing outside the folder
                return reply(404, "Not Found", b"not found\n")
        else:
            return reply(404, "Not Found", b"not found\n")
        if not f.is_file():
            return reply(404, "Not Found", b"not found\n")
        ctype = "text/javascript" if f.suffix in (".js", ".mjs") else (
            mimetypes.guess_type(f.name)[0] or "application/octet-stream")
        return reply(200, "OK", f.read_bytes(), ctype)

    async def _process_request(self, connection, request):
        if request.path.split("?", 1)[0] == "/ws":
            return None  # go on with the WebSocket handshake
        return self._file_response(connection, request.path)

    async def _handler(self, ws):
        self.clients.add(ws)
        try:
            if self.hello is not None:
                await ws.send(json.dumps(self.hello))
            async for _ in ws:  # the feed is one-way; read to notice the close
                pass
        except Exception:  # a client vanishing is not the server's problem
            pass
        finally:
            self.clients.discard(ws)

    # -- life cycle ---------------------------------------------------------------------------------
    def start(self) -> "WebServer":
        from websockets.asyncio.server import serve

        started = threading.Event()
        err: list = []

        async def main():
            try:
                self._server = await serve(self._handler, self.host, self.port,
                                           process_request=self._process_request, max_size=2 ** 16,
                                           logger=logging.getLogger("vpcalib.live.ws"))
            except OSError as e:
                err.append(e)
                started.set()
                return
            self.port = self._server.sockets[0].getsockname()[1]
            started.set()
            await self._server.wait_closed()

        def run():
            self._loop = asyncio.new_event_loop()
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(main())
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, name="vpcalib-web", daemon=True)
        self._thread.start()
        started.wait(30)
        if err:
            self._thread.join(5)
            raise OSError(f"cannot listen on {self.host}:{self.port}: {err[0]}")
        return self

    def broadcast(self, text: str) -> None:
        """Send ``text`` to every connected client (thread-safe, never blocks the caller)."""
        if not self.clients or self._loop is None:
            return
        from websockets.asyncio.server import broadcast

        def go():
            broadcast(set(self.clients), text)

        try:
            self._loop.call_soon_threadsafe(go)
        except RuntimeError:  # loop closed while stopping
            pass

    def close(self) -> None:
        if self._server is not None and self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._server.close)
        if self._thread is not None:
            self._thread.join(10)


__all__ = ["STATIC_DIR", "WebServer"]
