"""The state behind the editor's Starlette app: the model, the viewer and the connected clients,
with the startup and shutdown tasks (autosave, status polls), the delivery of frames and
messages to every tab, and each websocket's receive loop.

The event loop owns the model (every model call runs on it); the viewer's worker thread hands
its frames and status back with :meth:`asyncio.AbstractEventLoop.call_soon_threadsafe`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import threading
from importlib import resources

from .http_handlers import STATIC_FILES, HttpHandlers
from .messages import _dumps, _frame_header
from .protocol import Protocol, _Client
from .security import Security

log = logging.getLogger("sdfcsg.editor")

#: Seconds between autosaves of unsaved work and between status polls.
AUTOSAVE_S = 3.0
STATUS_S = 0.2


class EditorApp(Security, HttpHandlers, Protocol):
    """The state behind the Starlette app: the model, the viewer, the connected clients."""

    def __init__(self, model, viewer, token: str, host: str | None = None, port: int | None = None):
        self.model = model
        self.viewer = viewer
        self.token = token
        self.host = host
        self.port = port
        self.clients: list[_Client] = []
        self.loop: asyncio.AbstractEventLoop | None = None
        self.last_frame = None
        self.acked: int | None = None
        self.uploads: collections.OrderedDict = collections.OrderedDict()
        self.downloads: collections.OrderedDict = collections.OrderedDict()
        self.inputs = 0
        self.fit_future = None
        self.tasks: list[asyncio.Task] = []
        self.last_status = None
        # A frame the viewer finished before the event loop ran (serve() submits the document
        # first): kept for startup(), since the viewer renders nothing more until it is acked.
        self._early_frame = None
        self._loop_lock = threading.Lock()
        self.static = {}
        pkg = resources.files("sdfcsg.editor") / "static"
        for name in STATIC_FILES:
            self.static[name] = (pkg / name).read_bytes()

    # -- lifecycle --------------------------------------------------------------------------------------

    async def startup(self) -> None:
        with self._loop_lock:
            self.loop = asyncio.get_running_loop()
            early, self._early_frame = self._early_frame, None
        if early is not None:
            self._frame_ready(early)
        self.tasks = [asyncio.create_task(self._autosave_loop()), asyncio.create_task(self._status_loop())]

    async def shutdown(self) -> None:
        for t in self.tasks:
            t.cancel()
        for t in self.tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self.tasks = []
        with contextlib.suppress(Exception):
            self.model.autosave()

    async def _autosave_loop(self) -> None:
        while True:
            await asyncio.sleep(AUTOSAVE_S)
            try:
                self.model.autosave()
            except Exception as e:  # noqa: BLE001  (a full disk must not stop the editor)
                log.warning("autosave failed: %s", e)

    async def _status_loop(self) -> None:
        # A poll as well as the viewer's on_status callback: a viewer without one is still shown.
        while True:
            await asyncio.sleep(STATUS_S)
            try:
                self._status_changed(dict(self.viewer.status))
            except Exception:  # noqa: BLE001
                continue

    def on_status(self, status) -> None:
        """The viewer's status callback (worker thread): the compiling mark shows at once."""
        loop = self.loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._status_changed, dict(status))

    def _status_changed(self, status: dict) -> None:
        if status != self.last_status:
            self.last_status = status
            self.broadcast({"type": "status", **status})

    # -- sending ----------------------------------------------------------------------------------------

    def broadcast(self, msg: dict, skip: _Client | None = None) -> None:
        for c in self.clients:
            if c is not skip:
                c.put(msg)

    def state_msg(self) -> dict:
        return {"type": "state", **self.model.state()}

    def on_frame(self, frame) -> None:
        """The viewer's callback (worker thread): hand the frame to the event loop (or keep it for
        :meth:`startup` when the loop does not run yet)."""
        with self._loop_lock:
            loop = self.loop
            if loop is None:
                self._early_frame = frame
                return
        if not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._frame_ready, frame)

    def _frame_ready(self, frame) -> None:
        self.last_frame = frame
        live = [c for c in self.clients if not c.closed]
        if not live:
            self._ack_viewer(frame.id)  # nobody to show it to: do not hold the renderer back
            return
        for c in live:
            if not c.has_camera:
                self._send_camera(c)
            c.frame = frame  # latest wins: a frame not yet sent is replaced
            c.wake.set()

    def _send_camera(self, c: _Client) -> None:
        # The page's orbit starts from the viewer's camera, known once the first document loaded.
        camera = self.viewer.camera
        if camera:
            c.put({"type": "camera", **dict(camera)})
            c.has_camera = True

    def _ack_viewer(self, frame_id: int) -> None:
        if self.acked != frame_id:
            self.acked = frame_id
            with contextlib.suppress(Exception):
                self.viewer.ack(frame_id)

    async def _sender(self, c: _Client) -> None:
        ws = c.ws
        while not c.closed:
            await c.wake.wait()
            c.wake.clear()
            while c.outbox and not c.closed:
                await ws.send_text(_dumps(c.outbox.popleft()))
            if c.frame is not None and c.in_flight is None and not c.closed:
                frame, c.frame = c.frame, None
                header = _frame_header(frame)
                header["inputs"] = c.seq_for(int(getattr(frame, "inputs", 0) or 0))
                h = _dumps(header).encode()
                c.in_flight = frame.id
                await ws.send_bytes(len(h).to_bytes(4, "little") + h + frame.jpeg)

    # -- the websocket ----------------------------------------------------------------------------------

    async def websocket(self, ws) -> None:
        from starlette.responses import PlainTextResponse

        if not (self.host_ok(ws.headers) and self.token_ok(ws) and self.origin_ok(ws.headers, required=True)):
            try:
                await ws.send_denial_response(PlainTextResponse("forbidden", status_code=403))
            except RuntimeError:
                await ws.close(code=1008)
            return
        if self.loop is None:
            self.loop = asyncio.get_running_loop()
        await ws.accept()
        c = _Client(ws)
        self.clients.append(c)
        c.put(self.state_msg())
        self._send_camera(c)
        if self.last_status is not None:
            c.put({"type": "status", **self.last_status})
        if self.last_frame is not None:
            c.frame = self.last_frame
        sender = asyncio.create_task(self._sender(c))
        try:
            while not c.closed:
                receiver = asyncio.ensure_future(ws.receive())
                done, _ = await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
                if receiver not in done:  # the sender failed or the client was dropped
                    receiver.cancel()
                    break
                event = receiver.result()
                if event["type"] == "websocket.disconnect":
                    break
                if event.get("text") is not None:
                    await self.handle_text(c, event["text"])
                elif event.get("bytes") is not None:
                    c.put({"type": "error", "seq": None, "key": None,
                           "message": "binary messages are not accepted: send JSON text"})
        except Exception as e:  # noqa: BLE001  (a broken connection ends this client only)
            log.debug("websocket ended: %r", e)
        finally:
            c.closed = True
            c.wake.set()
            if c in self.clients:
                self.clients.remove(c)
            sender.cancel()
            with contextlib.suppress(BaseException):
                await sender
            with contextlib.suppress(Exception):
                await ws.close()
            # A frame that only this client had in flight must not stall the renderer.
            if c.in_flight is not None:
                self._ack_viewer(c.in_flight)

