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
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import io
import json
import logging
import math
import os
import secrets
import socket
import sys
import threading
from importlib import resources

from ..mesh import FORMATS as EXPORT_FORMATS

log = logging.getLogger("sdfcsg.editor")

#: Largest websocket text message accepted (a whole scene fits many times over).
MAX_MESSAGE = 1 << 20
#: Largest uploaded target image (encoded bytes) and its largest side in pixels.
MAX_UPLOAD = 32 << 20
MAX_UPLOAD_SIDE = 4096
#: Uploads and downloads kept in memory (the oldest go first).
MAX_UPLOADS = 16
MAX_DOWNLOADS = 16
#: Messages queued for a client that does not read them before it is dropped.
MAX_OUTBOX = 2000
#: Seconds between autosaves of unsaved work and between status polls.
AUTOSAVE_S = 3.0
STATUS_S = 0.2

STATIC_FILES = {"index.html": "text/html; charset=utf-8", "editor.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}
EXPORT_MEDIA = {"stl": "model/stl", "obj": "model/obj", "ply": "application/octet-stream",
                "glb": "model/gltf-binary", "3mf": "model/3mf"}
AOVS = {"shaded": None, "normal": "normal", "depth": "depth", "ao": "ao"}
#: Ops the model applies itself (the rest are the server's own).
MODEL_OPS = frozenset(("set", "set_field", "add", "wrap", "delete", "duplicate", "move", "rename", "select",
                       "lights", "set_values", "restore", "discard_recovery"))
SERVER_OPS = frozenset(("undo", "redo", "save", "save_as", "camera", "aov", "resize", "pick", "ack", "export",
                        "screenshot", "compare", "fit_start", "fit_stop", "frame_all", "hello"))
COOKIE = "sdfcsg_token"
_FAILED = object()  # a worker job that failed (its error already went to the page)


class MessageError(ValueError):
    """A browser message that was refused; ``key`` names the field it is about."""

    def __init__(self, key: str | None, message: str):
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key


# -- checks of message fields ------------------------------------------------------------------------------

def _number(msg: dict, key: str, lo: float | None = None, hi: float | None = None, default=None,
            integer: bool = False, open_lo: bool = False) -> float:
    v = msg.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not float(v).is_integer()):
        raise MessageError(key, f"expected {'an integer' if integer else 'a number'}, got {_show(v)}")
    v = float(v)
    if not math.isfinite(v):
        raise MessageError(key, f"must be finite, got {v}")
    if lo is not None and (v <= lo if open_lo else v < lo):
        raise MessageError(key, f"must be {'>' if open_lo else '>='} {lo:g}, got {v:g}")
    if hi is not None and v > hi:
        raise MessageError(key, f"must be <= {hi:g}, got {v:g}")
    return int(v) if integer else v


def _vec3(msg: dict, key: str) -> list[float]:
    v = msg.get(key)
    if not isinstance(v, list) or len(v) != 3:
        raise MessageError(key, f"expected a list of 3 numbers, got {_show(v)}")
    return [_number({key: x}, key) for x in v]


def _show(v) -> str:
    text = repr(v) if not isinstance(v, (list, dict, str)) else json.dumps(v)[:40]
    return text if len(text) <= 40 else text[:37] + "..."


def _frame_header(frame) -> dict:
    if dataclasses.is_dataclass(frame):
        d = {f.name: getattr(frame, f.name) for f in dataclasses.fields(frame) if f.name != "jpeg"}
    else:
        d = {k: v for k, v in vars(frame).items() if k != "jpeg"}
    return {k: v for k, v in d.items() if isinstance(v, (int, float, str, bool, type(None)))}


class _Client:
    """One websocket: an outbox of text messages and at most one frame in flight."""

    def __init__(self, ws):
        self.ws = ws
        self.outbox: collections.deque = collections.deque()
        self.frame = None           # the newest frame not yet sent
        self.in_flight: int | None = None
        self.wake = asyncio.Event()
        self.inputs: collections.deque = collections.deque()  # (global input number, this client's seq)
        self.seen_seq = 0
        self.closed = False
        self.has_camera = False
        self.jobs: set[str] = set()  # worker jobs this client is waiting for (one of each kind)

    def put(self, msg: dict) -> None:
        if self.closed:
            return
        self.outbox.append(msg)
        if len(self.outbox) > MAX_OUTBOX:
            self.closed = True  # a client that does not read is dropped rather than buffered forever
        self.wake.set()

    def seq_for(self, inputs: int) -> int:
        while self.inputs and self.inputs[0][0] <= inputs:
            self.seen_seq = self.inputs.popleft()[1]
        return self.seen_seq


class EditorApp:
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

    # -- security ---------------------------------------------------------------------------------------

    def host_ok(self, headers) -> bool:
        """The Host header names this server: a loopback name or the bound host, and the bound port."""
        host = headers.get("host", "")
        if not host or len(host) > 300:
            return False
        name, _, port = host.rpartition(":") if not host.endswith("]") else (host, "", "")
        if not name:
            name, port = port, ""
        name = name.strip("[]").lower()
        allowed = {"127.0.0.1", "localhost", "::1"}
        if self.host:
            allowed.add(self.host.strip("[]").lower())
        if name not in allowed and not (self.host in ("0.0.0.0", "::") and _is_ip(name)):
            # A name the page was not served under could be DNS-rebound to us; an address
            # literal cannot (and a wildcard bind is reached by this machine's addresses).
            return False
        if self.port is not None:
            return port == str(self.port) or (not port and self.port == 80)
        return True

    def token_ok(self, conn) -> bool:
        given = conn.query_params.get("token")
        if given is not None:
            return secrets.compare_digest(given.encode(), self.token.encode())
        for name, value in conn.cookies.items():
            if name.startswith(COOKIE) and secrets.compare_digest(value.encode(), self.token.encode()):
                return True
        return False

    def origin_ok(self, headers, required: bool) -> bool:
        origin = headers.get("origin")
        if origin is None:
            return not required
        return origin == f"http://{headers.get('host', '')}"

    def cookie_name(self) -> str:
        # Cookies are shared between ports of one host: one name per server keeps two editors apart.
        return f"{COOKIE}_{self.port}" if self.port else COOKIE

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

    async def handle_text(self, c: _Client, text: str) -> None:
        seq = None
        try:
            if len(text) > MAX_MESSAGE:
                raise MessageError(None, f"message too large: {len(text)} characters (at most {MAX_MESSAGE})")
            try:
                msg = json.loads(text)
            except (ValueError, RecursionError):
                raise MessageError(None, "not a JSON message") from None
            if not isinstance(msg, dict):
                raise MessageError(None, "a message must be a JSON object")
            seq = msg.get("seq")
            if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2 ** 53):
                seq = None
                raise MessageError("seq", "expected a non-negative integer")
            op = msg.get("op")
            if not isinstance(op, str) or op not in MODEL_OPS | SERVER_OPS:
                raise MessageError("op", f"unknown op {_show(op)}")
            await self.dispatch(c, op, msg, seq)
        except ValueError as e:  # MessageError and the model's EditError (a ValueError with .key)
            c.put({"type": "error", "seq": seq, "key": getattr(e, "key", None), "message": str(e)})
        except OSError as e:
            c.put({"type": "error", "seq": seq, "key": None, "message": f"{e.filename or ''}: {e.strerror or e}"})
        except Exception as e:  # noqa: BLE001  (untrusted input never ends the server)
            log.exception("message failed")
            c.put({"type": "error", "seq": seq, "key": None, "message": f"internal error: {type(e).__name__}: {e}"})

    def _input(self, c: _Client, seq: int | None) -> int:
        """A global input number for the viewer; frames map it back to each client's own seq."""
        self.inputs += 1
        if seq is not None:
            c.inputs.append((self.inputs, seq))
            while len(c.inputs) > 4096:
                c.inputs.popleft()
        return self.inputs

    def submit(self, c: _Client | None = None, seq: int | None = None) -> None:
        m = self.model
        inputs = self._input(c, seq) if c is not None else self._next_input()
        self.viewer.submit(m.document(), m.version, m.structure, m.values(), inputs=inputs)

    def _next_input(self) -> int:
        self.inputs += 1
        return self.inputs

    def changed(self, c: _Client | None, seq: int | None, version_before: int) -> None:
        """After a model call: tell every tab, and re-render if the document changed."""
        if self.model.version != version_before:
            self.submit(c, seq)
        self.broadcast(self.state_msg())

    async def dispatch(self, c: _Client, op: str, msg: dict, seq: int | None) -> None:
        m = self.model
        v0 = m.version
        if op in MODEL_OPS:
            body = {k: v for k, v in msg.items() if k != "seq"}
            m.apply(body)
            self.changed(c, seq, v0)
        elif op == "hello":
            c.put(self.state_msg())
        elif op in ("undo", "redo"):
            if getattr(m, op)():
                self.changed(c, seq, v0)
            else:
                c.put({"type": "error", "seq": seq, "key": None, "message": f"nothing to {op}"})
        elif op == "save":
            path = m.save()
            self.broadcast(self.state_msg())
            c.put({"type": "result", "op": "save", "seq": seq, "file": os.path.basename(path)})
        elif op == "save_as":
            name = msg.get("name")
            if not isinstance(name, str) or not 0 < len(name) <= 255:
                raise MessageError("name", f"expected a file name, got {_show(name)}")
            path = m.save(name)
            self.broadcast(self.state_msg())
            c.put({"type": "result", "op": "save_as", "seq": seq, "file": os.path.basename(path)})
        elif op == "camera":
            camera = {k: _vec3(msg, k) for k in ("origin", "target", "up")}
            camera["fov"] = _number(msg, "fov", 0.0, 179.0, open_lo=True)
            if camera["origin"] == camera["target"]:
                raise MessageError("target", "must differ from origin")
            if not any(camera["up"]):
                raise MessageError("up", "must not be zero")
            interactive = msg.get("interactive", False)
            if not isinstance(interactive, bool):
                raise MessageError("interactive", f"expected true or false, got {_show(interactive)}")
            self.viewer.set_camera(camera, interactive, inputs=self._input(c, seq))
            self.broadcast({"type": "camera", **camera}, skip=c)
        elif op == "aov":
            aov = msg.get("aov")
            if aov is not None and (not isinstance(aov, str) or aov not in AOVS):
                raise MessageError("aov", f"expected one of {', '.join(AOVS)}, got {_show(aov)}")
            self.viewer.set_aov(AOVS[aov] if aov else None)
            self.broadcast({"type": "aov", "aov": aov or "shaded"})
        elif op == "resize":
            w = _number(msg, "width", 16, 2048, integer=True)
            h = _number(msg, "height", 16, 2048, integer=True)
            self.viewer.set_resolution(w, h)
        elif op == "ack":
            fid = msg.get("frame")
            if isinstance(fid, int) and not isinstance(fid, bool) and fid == c.in_flight:
                c.in_flight = None
                self._ack_viewer(fid)
                c.wake.set()
        elif op == "pick":
            x = _number(msg, "x", 0.0, 1.0)
            y = _number(msg, "y", 0.0, 1.0)
            self._spawn(self._pick(c, seq, x, y), c, "pick")
        elif op == "frame_all":
            self._spawn(self._frame_all(c, seq), c, "frame_all")
        elif op == "export":
            fmt = msg.get("format", "stl")
            if not isinstance(fmt, str) or fmt.lower() not in EXPORT_FORMATS:
                raise MessageError("format", f"expected one of {', '.join(EXPORT_FORMATS)}, got {_show(fmt)}")
            edge = _number(msg, "edge_length", 1e-3, 10.0, default=0.02)
            self._spawn(self._export(c, seq, fmt.lower(), edge), c, "export")
        elif op == "screenshot":
            self._spawn(self._screenshot(c, seq), c, "screenshot")
        elif op == "compare":
            self._spawn(self._compare(c, seq), c, "compare")
        elif op == "fit_start":
            self._fit_start(c, seq, msg)
        elif op == "fit_stop":
            self.viewer.stop_fit()

    # -- long jobs on the worker ------------------------------------------------------------------------

    def _spawn(self, coro, c: _Client | None = None, op: str | None = None) -> None:
        if c is not None:
            if op in c.jobs:
                coro.close()
                raise MessageError("op", f"{op} is already running")
            c.jobs.add(op)
        task = asyncio.ensure_future(coro)
        if c is not None:
            task.add_done_callback(lambda t: c.jobs.discard(op))
        self.tasks.append(task)
        task.add_done_callback(lambda t: t in self.tasks and self.tasks.remove(t))

    async def _job(self, c: _Client, seq, op: str, future):
        try:
            return await asyncio.wrap_future(future)
        except Exception as e:  # noqa: BLE001  (the job's error goes to the page that asked)
            c.put({"type": "error", "seq": seq, "key": getattr(e, "key", None) if isinstance(e, ValueError) else None,
                   "op": op, "message": str(e) or type(e).__name__})
            return _FAILED

    def _download(self, data: bytes, name: str, media: str) -> str:
        did = secrets.token_urlsafe(12)
        self.downloads[did] = (data, name, media)
        while len(self.downloads) > MAX_DOWNLOADS:
            self.downloads.popitem(last=False)
        return f"/download/{did}"

    def _stem(self) -> str:
        f = self.model.state().get("file") or "scene.json"
        return os.path.splitext(os.path.basename(f))[0] or "scene"

    async def _pick(self, c, seq, x, y):
        path = await self._job(c, seq, "pick", self.viewer.pick(x, y))
        if path is not _FAILED:  # None (background) clears the selection
            v0 = self.model.version
            try:
                self.model.apply({"op": "select", "path": path})
            except ValueError as e:  # the document changed since the frame: the path may be gone
                c.put({"type": "error", "seq": seq, "key": "path", "message": str(e)})
                return
            self.changed(None, None, v0)
            c.put({"type": "result", "op": "pick", "seq": seq, "path": path})

    async def _frame_all(self, c, seq):
        doc = self.model.document()
        bounds = await self._job(c, seq, "frame_all", self.viewer.job(_body_bounds, doc))
        if bounds is not _FAILED:
            c.put({"type": "result", "op": "frame_all", "seq": seq, **bounds})

    async def _export(self, c, seq, fmt, edge):
        data = await self._job(c, seq, "export", self.viewer.export(fmt, edge))
        if data is not _FAILED:
            name = f"{self._stem()}.{fmt}"
            url = self._download(bytes(data), name, EXPORT_MEDIA[fmt])
            c.put({"type": "result", "op": "export", "seq": seq, "url": url, "name": name, "bytes": len(data)})

    async def _screenshot(self, c, seq):
        data = await self._job(c, seq, "screenshot", self.viewer.screenshot())
        if data is not _FAILED:
            name = f"{self._stem()}.png"
            url = self._download(bytes(data), name, "image/png")
            c.put({"type": "result", "op": "screenshot", "seq": seq, "url": url, "name": name})

    async def _compare(self, c, seq):
        res = await self._job(c, seq, "compare", self.viewer.compare())
        if res is not _FAILED:
            res = dict(res)
            sheet = res.pop("sheet_png", None)
            out = {"type": "result", "op": "compare", "seq": seq, "figures": _json_ready(res)}
            if sheet:
                out["sheet"] = self._download(bytes(sheet), f"{self._stem()}-compare.png", "image/png")
            c.put(out)

    def _fit_start(self, c, seq, msg):
        if self.fit_future is not None and not self.fit_future.done():
            raise MessageError(None, "a fit is running: Stop it first")
        keys = msg.get("keys")
        if not isinstance(keys, list) or not 0 < len(keys) <= 256 or not all(
                isinstance(k, str) and 0 < len(k) <= 200 for k in keys):
            raise MessageError("keys", "expected a list of parameter keys (1 to 256)")
        known = self.model.values()
        for k in keys:
            if k not in known:
                raise MessageError("keys", f"no parameter {_show(k)}")
        iterations = _number(msg, "iterations", 1, 100_000, default=100, integer=True)
        lr = _number(msg, "lr", 0.0, 10.0, default=0.02, open_lo=True)
        targets = msg.get("targets")
        if not isinstance(targets, list) or not 0 < len(targets) <= 16:
            raise MessageError("targets", "expected 1 to 16 target images (upload them first)")
        tl = []
        for t in targets:
            if not isinstance(t, dict) or not isinstance(t.get("image"), str) or t["image"] not in self.uploads:
                shown = _show(t.get("image") if isinstance(t, dict) else t)
                raise MessageError("targets", f"no uploaded image {shown}")
            cam = t.get("camera", "view")
            if cam not in ("view", "scene"):
                raise MessageError("targets", f"camera: expected \"view\" or \"scene\", got {_show(cam)}")
            view = self.viewer.camera if cam == "view" else None
            tl.append((dict(view) if view else None, self.uploads[t["image"]]))
        loop = self.loop

        def progress(iteration, loss, values=None):
            # Worker thread: hand the figures to the loop.
            msg = {"type": "fit", "iteration": int(iteration), "loss": float(loss)}
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.broadcast, msg)

        self.fit_future = self.viewer.fit(tl, keys, iterations=iterations, lr=lr, on_progress=progress)
        self.broadcast({"type": "fit", "running": True, "iteration": 0, "loss": None})
        self._spawn(self._fit_done(c, seq, self.fit_future))

    async def _fit_done(self, c, seq, future):
        res = await self._job(c, seq, "fit", future)
        self.broadcast({"type": "fit", "running": False, "iteration": None, "loss": None})
        if res is _FAILED or not isinstance(res, dict):
            return
        values = res.get("values") or {}
        if values:
            v0 = self.model.version
            try:
                self.model.apply({"op": "set_values", "values": values})
            except ValueError as e:
                c.put({"type": "error", "seq": seq, "key": getattr(e, "key", None), "message": str(e)})
                return
            self.changed(None, None, v0)
        loss = _json_ready(list(res.get("loss", [])))
        c.put({"type": "result", "op": "fit", "seq": seq, "loss": loss, "values": _json_ready(values)})

    # -- HTTP -------------------------------------------------------------------------------------------

    def _refuse(self, request):
        from starlette.responses import PlainTextResponse

        if not self.host_ok(request.headers) or not self.token_ok(request) or not self.origin_ok(
                request.headers, required=False):
            return PlainTextResponse("forbidden", status_code=403)
        return None

    async def index(self, request):
        from starlette.responses import Response

        if (bad := self._refuse(request)) is not None:
            return bad
        r = Response(self.static["index.html"], media_type=STATIC_FILES["index.html"], headers={
            "Cache-Control": "no-store", "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY",
            # Connections to this server only; no other site may frame the page. (Scripts stay
            # unrestricted: test and benchmark drivers evaluate code in the page.)
            "Content-Security-Policy": "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; "
                                       "form-action 'none'"})
        r.set_cookie(self.cookie_name(), self.token, httponly=True, samesite="strict", path="/")
        return r

    async def favicon(self, request):
        from starlette.responses import Response

        return Response(status_code=204)  # no icon; saves a 404 in the console

    async def static_file(self, request):
        from starlette.responses import PlainTextResponse, Response

        if (bad := self._refuse(request)) is not None:
            return bad
        name = request.path_params["name"]
        if name not in self.static:
            return PlainTextResponse("not found", status_code=404)
        return Response(self.static[name], media_type=STATIC_FILES[name], headers={"Cache-Control": "no-store"})

    async def download(self, request):
        from starlette.responses import PlainTextResponse, Response

        if (bad := self._refuse(request)) is not None:
            return bad
        item = self.downloads.get(request.path_params["id"])
        if item is None:
            return PlainTextResponse("not found", status_code=404)
        data, name, media = item
        return Response(data, media_type=media, headers={"Content-Disposition": f'attachment; filename="{name}"'})

    async def upload(self, request):
        from starlette.responses import JSONResponse

        if (bad := self._refuse(request)) is not None:
            return bad
        size = request.headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_UPLOAD):
            return JSONResponse({"error": f"upload too large (at most {MAX_UPLOAD >> 20} MiB)"}, status_code=413)
        chunks, total = [], 0
        async for chunk in request.stream():
            total += len(chunk)
            if total > MAX_UPLOAD:
                return JSONResponse({"error": f"upload too large (at most {MAX_UPLOAD >> 20} MiB)"}, status_code=413)
            chunks.append(chunk)
        try:
            img = _decode_image(b"".join(chunks))
        except ValueError as e:
            return JSONResponse({"error": str(e)}, status_code=400)
        uid = secrets.token_urlsafe(9)
        self.uploads[uid] = img
        while len(self.uploads) > MAX_UPLOADS:
            self.uploads.popitem(last=False)
        return JSONResponse({"id": uid, "width": int(img.shape[1]), "height": int(img.shape[0])})


def _decode_image(data: bytes):
    """An uploaded target image as HxWx3 linear float32 (Pillow decodes; sRGB is undone)."""
    import numpy as np
    from PIL import Image

    from sdfcsg.render import srgb_decode

    if not data:
        raise ValueError("upload: empty body")
    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            if max(w, h) > MAX_UPLOAD_SIDE:
                raise ValueError(f"upload: image too large ({w}x{h}; at most {MAX_UPLOAD_SIDE} pixels a side)")
            rgb = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001  (Pillow raises many kinds for broken data)
        raise ValueError(f"upload: not an image Pillow can read ({type(e).__name__})") from None
    return srgb_decode(rgb).astype(np.float32)


def _dumps(msg) -> str:
    """JSON text the page can parse: NaN and infinities (a diverging fit's loss) become null."""
    try:
        return json.dumps(msg, allow_nan=False)
    except (ValueError, TypeError):
        return json.dumps(_json_ready(msg), allow_nan=False)


def _json_ready(obj, depth: int = 0):
    import numpy as np

    if depth > 20:
        return None
    if isinstance(obj, dict):
        return {str(k): _json_ready(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v, depth + 1) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_ready(obj.tolist(), depth + 1)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(float(obj)) else None
    if isinstance(obj, (np.integer, int, bool, str)) or obj is None:
        return obj.item() if isinstance(obj, np.generic) else obj
    return str(obj)


def _body_bounds(doc: dict) -> dict:
    """Centre and radius of the body's bounds (runs on the viewer's worker thread)."""
    import numpy as np

    import sdfcsg as sc

    lo, hi = (np.asarray(v, dtype=float) for v in sc.scene_from_dict(doc).body.bounds())
    # A half-space is unbounded: frame the finite part (an axis without one spans [-1, 1]).
    big = ~(np.isfinite(lo) & np.isfinite(hi)) | (hi - lo > 1e6)
    lo, hi = np.where(big, -1.0, lo), np.where(big, 1.0, hi)
    return {"center": ((lo + hi) / 2).tolist(), "radius": float(np.linalg.norm(hi - lo) / 2) or 1.0}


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
          ready=None) -> int:
    """Run the editor on ``path`` (a scene file, a new file name, or None for a new scene) until Ctrl+C.

    Binds ``host:port`` (port 0: a free one), prints ``sdfcsg edit: http://HOST:PORT/?token=...``
    and opens that URL in the browser unless ``open_browser`` is false. ``allow_paths``: folders
    outside the scene's own that its file names may point into. ``ready(url)``, if given, is
    called once the server listens. Returns 0."""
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
                    on_status=status_relay)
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


def _is_ip(name: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def cli_edit(args) -> int:
    """``sdfcsg edit``: the command line's entry point."""
    return serve(args.scene, host=args.host, port=args.port, open_browser=not args.no_browser,
                 allow_paths=tuple(args.allow_paths), resolution=args.res or (512, 384))
