"""The editor's web server: a Starlette app that connects the page to the model and the viewer.

One websocket ``/ws`` carries JSON text messages both ways and the viewer's frames as binary
messages (4-byte little-endian header length, JSON header, JPEG bytes). The page, its files,
downloads, uploads and the websocket all need the random token of this run (``/?token=...``, then
an HttpOnly cookie); the websocket also checks ``Origin`` and every request its ``Host`` header
(DNS rebinding). Browser messages are untrusted: every field is checked for type, size and range
before use, and a bad message gets an ``error`` reply, never a crash.

The event loop owns the model (every model call runs on it) and never waits on the viewer's
worker thread: viewer futures are awaited through :func:`asyncio.wrap_future` and the worker's
callbacks come back with :meth:`asyncio.AbstractEventLoop.call_soon_threadsafe`.

Protocol. Client -> server: ``{"op": ..., "seq": n, ...}`` with the model's ops (``set``,
``set_field``, ``add``, ``wrap``, ``delete``, ``duplicate``, ``move``, ``rename``, ``select``,
``lights``, ``set_values``, ``restore``, ``discard_recovery``) and ``undo``, ``redo``, ``save``,
``save_as`` {name}, ``camera`` {origin, target, up, fov, interactive}, ``aov`` {aov: shaded |
normal | depth | ao}, ``resize`` {width, height}, ``pick`` {x, y}, ``ack`` {frame}, ``export``
{format, edge_length}, ``screenshot``, ``compare``, ``frame_all``, ``fit_start`` {keys,
iterations, lr, targets: [{image: upload id, camera: "view" | "scene"}]}, ``fit_stop``, ``hello``
(the state again). Server -> client: ``{"type": "state", ...}`` to every tab after each change,
``{"type": "camera", ...}`` (another tab moved the view), ``{"type": "error", "seq", "key",
"message"}`` to the sender, ``{"type": "status", ...}`` (the viewer's), ``{"type": "result", "op",
...}`` (downloads as ``/download/<id>`` urls), ``{"type": "fit", "iteration", "loss"}``, and binary
frames whose header's ``inputs`` is the receiving tab's last ``seq`` the frame reflects. Target
images for a fit are uploaded by ``POST /upload`` (the body is the image file).

The server is made of parts, one module each: :mod:`.app` (:class:`EditorApp`: the clients,
frames, lifecycle and websocket loop), :mod:`.protocol` (the messages and their jobs),
:mod:`.security` (token, Host and Origin checks), :mod:`.http_handlers` (the page, downloads,
uploads) and :mod:`.messages` (checks of message fields, JSON out); this module makes the app
and runs it.
"""

from __future__ import annotations

import contextlib
import secrets
import socket
import sys
import threading

from .app import EditorApp
from .messages import MAX_MESSAGE, MessageError

__all__ = ["EditorApp", "MessageError", "create_app", "serve"]


def create_app(model, viewer, token: str, host: str | None = None, port: int | None = None):
    """The Starlette app of the editor for ``model`` (an :class:`~sdfcsg.editor.model.EditorModel`) and
    ``viewer`` (a :class:`~sdfcsg.editor.viewer.Viewer` whose frames it streams; the app does not
    create or close it). ``token``: the secret every request needs. ``host``/``port``: the bound
    address the ``Host`` header must name (``port`` None: any port). ``app.state.editor`` is the
    :class:`EditorApp`; pass its :meth:`EditorApp.on_frame` as the viewer's ``on_frame``."""
    from starlette.applications import Starlette
    from starlette.routing import Route, WebSocketRoute

    ed = EditorApp(model, viewer, token, host, port)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await ed.startup()
        try:
            yield
        finally:
            await ed.shutdown()

    app = Starlette(routes=[
        Route("/", ed.index),
        Route("/favicon.ico", ed.favicon),
        Route("/static/{name}", ed.static_file),
        Route("/download/{id}", ed.download),
        Route("/upload", ed.upload, methods=["POST"]),
        WebSocketRoute("/ws", ed.websocket),
    ], lifespan=lifespan)
    app.state.editor = ed
    return app


class _FrameRelay:
    """Forwards the viewer's callbacks (frames, status) to the app, made after the viewer."""

    def __init__(self):
        self.target = None

    def __call__(self, item):
        if self.target is not None:
            self.target(item)


def serve(path=None, host="127.0.0.1", port=0, open_browser=True, allow_paths=(), resolution=(512, 384),
          ready=None, warmup=True) -> int:
    """Run the editor on ``path`` (a scene file, a new file name, or None for a new scene) until Ctrl+C.

    Binds ``host:port`` (port 0: a free one), prints ``sdfcsg edit: http://HOST:PORT/?token=...``
    and opens that URL in the browser unless ``open_browser`` is false. ``allow_paths``: folders
    outside the scene's own that its file names may point into. ``ready(url)``, if given, is
    called once the server listens. ``warmup``: compile each new structure's faster inlined
    kernels in a helper process (``sdfcsg.editor.warmup``) while the frames use the tape; without
    it they compile in this process once the structure is stable, a pause of the compile's
    length. Returns 0."""
    import uvicorn

    from .model import EditorModel
    from .viewer import Viewer

    if not (_has("websockets") or _has("wsproto")):
        # uvicorn would serve the page and then refuse every websocket upgrade with a log line.
        raise RuntimeError("sdfcsg edit needs a websocket implementation for uvicorn: pip install websockets")
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"--port: expected 0 to 65535, got {port!r}")
    model = EditorModel(path, allow_paths=tuple(allow_paths))
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # accepted sockets inherit it (Linux)
    sock.bind((host, port))
    sock.listen(128)  # connections wait in the backlog from now on, before uvicorn takes over
    port = sock.getsockname()[1]
    token = secrets.token_urlsafe(32)
    relay, status_relay = _FrameRelay(), _FrameRelay()
    viewer = Viewer(relay, resolution=tuple(resolution), base=model.folder, allow_paths=tuple(allow_paths),
                    on_status=status_relay, warmup=warmup)
    try:
        app = create_app(model, viewer, token, host=host, port=port)
        relay.target = app.state.editor.on_frame
        status_relay.target = app.state.editor.on_status
        viewer.submit(model.document(), model.version, model.structure, model.values())
        shown = f"[{host}]" if ":" in host else host
        url = f"http://{shown}:{port}/?token={token}"
        print(f"sdfcsg edit: {url}", flush=True)
        if host not in ("127.0.0.1", "localhost", "::1"):
            print(f"sdfcsg edit: warning: listening on {host}: anyone with the URL can edit "
                  f"{model.path or 'the scene'}", file=sys.stderr)
        config = uvicorn.Config(app, log_level="warning", ws_max_size=MAX_MESSAGE + 1024, lifespan="on",
                                ws=_ws_protocol())
        server = uvicorn.Server(config)
        if open_browser:
            import webbrowser

            threading.Timer(0.3, lambda: webbrowser.open(url)).start()
        if ready is not None:
            ready(url)
        server.run(sockets=[sock])
    finally:
        viewer.close()
        with contextlib.suppress(Exception):
            model.autosave()
        sock.close()
    return 0


def _ws_protocol() -> str:
    """uvicorn's websocket implementation: websockets (its sans-I/O one where this uvicorn has it)
    or wsproto."""
    from uvicorn.config import WS_PROTOCOLS

    if _has("websockets"):
        return "websockets-sansio" if "websockets-sansio" in WS_PROTOCOLS else "websockets"
    return "wsproto"



def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None

