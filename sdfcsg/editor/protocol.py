"""The editor server's websocket protocol: one connected client's state, the checks and dispatch
of its messages, and the long jobs they start on the viewer's worker (a part of
:class:`.app.EditorApp`; the messages are listed in :mod:`.server`'s docstring).

The event loop owns the model and never waits on the worker: viewer futures are awaited through
:func:`asyncio.wrap_future`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import os
import secrets

from ..mesh import FORMATS as EXPORT_FORMATS
from .document import OPS
from .messages import MAX_MESSAGE, MessageError, _json_ready, _number, _show, _vec3

log = logging.getLogger("sdfcsg.editor")

#: Downloads kept in memory (the oldest go first).
MAX_DOWNLOADS = 16
#: Messages queued for a client that does not read them before it is dropped.
MAX_OUTBOX = 2000
EXPORT_MEDIA = {"stl": "model/stl", "obj": "model/obj", "ply": "application/octet-stream",
                "glb": "model/gltf-binary", "3mf": "model/3mf"}
AOVS = {"shaded": None, "normal": "normal", "depth": "depth", "ao": "ao"}
#: Ops the model applies itself (the rest are the server's own).
MODEL_OPS = frozenset(OPS)
SERVER_OPS = frozenset(("undo", "redo", "save", "save_as", "camera", "aov", "resize", "pick", "ack", "export",
                        "screenshot", "compare", "fit_start", "fit_stop", "frame_all", "hello"))
_FAILED = object()  # a worker job that failed (its error already went to the page)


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


class Protocol:
    """The websocket messages of :class:`.app.EditorApp` (it holds ``model``, ``viewer``,
    ``clients``, ``inputs``, ``uploads``, ``downloads``, ``fit_future`` and ``loop``)."""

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


def _body_bounds(doc: dict) -> dict:
    """Centre and radius of the body's bounds (runs on the viewer's worker thread)."""
    import numpy as np

    import sdfcsg as sc

    lo, hi = (np.asarray(v, dtype=float) for v in sc.scene_from_dict(doc).body.bounds())
    # A half-space is unbounded: frame the finite part (an axis without one spans [-1, 1]).
    big = ~(np.isfinite(lo) & np.isfinite(hi)) | (hi - lo > 1e6)
    lo, hi = np.where(big, -1.0, lo), np.where(big, 1.0, hi)
    return {"center": ((lo + hi) / 2).tolist(), "radius": float(np.linalg.norm(hi - lo) / 2) or 1.0}

