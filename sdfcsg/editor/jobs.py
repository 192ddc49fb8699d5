"""The viewer's jobs on its worker thread: pick, export, screenshot, compare and fit (a part of
:class:`.viewer.Viewer`, whose public methods queue them)."""

from __future__ import annotations

import io
import math
import os
import tempfile
import time

import numpy as np

from .pick import pick_path

#: Largest sampling grid of an export from the page (256 MiB of float32): a small edge on a big
#: body is refused with the mesher's own message instead of holding the worker for minutes.
EXPORT_MAX_SAMPLES = 1 << 26
#: The compare job's grid edge as a share of the body's largest extent (about `sdfcsg compare`'s
#: 0.02 for the unit-scale examples), so its meshes have a bounded size at any scale.
COMPARE_EDGE_FRACTION = 0.01


def _plain_json(obj):
    """``obj`` with non-finite floats as None and tuples as lists (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _plain_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain_json(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


class _FitStopped(Exception):
    pass


class Jobs:
    """The work behind :meth:`.viewer.Viewer.pick`, ``export``, ``screenshot``, ``compare`` and
    ``fit``."""

    def _sync(self) -> None:
        """Before a job: the pending document and camera applied (the next frame shows them)."""
        changed, compiled, _ = self._apply()
        if changed:
            self._stale = True
            self._stale_compiled = self._stale_compiled or compiled
        if self._scene is None:
            raise RuntimeError("no scene yet: submit a document first")

    def _pick(self, x: float, y: float):
        from ..render import mitsuba

        self._sync()
        if self._mi_scene is None:
            raise RuntimeError("no scene loaded yet")
        mi = mitsuba()
        sensor = self._mi_scene.sensors()[0]
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(x, y), mi.Point2f(0.5, 0.5))
        o = np.array(ray.o, dtype=np.float64).ravel()
        d = np.array(ray.d, dtype=np.float64).ravel()
        d /= np.linalg.norm(d)
        return pick_path(self._scene.body, o, d, float(np.array(ray.maxt).ravel()[0]))

    def _export(self, fmt: str, edge: float) -> bytes:
        self._sync()
        with tempfile.TemporaryDirectory(prefix="sdfcsg-export-") as tmp:
            path = os.path.join(tmp, "body." + fmt)
            try:
                self._scene.body.export(path, edge_length=edge, max_samples=EXPORT_MAX_SAMPLES)
            except ValueError as e:  # (its message names the file: here a temporary one)
                raise ValueError(str(e).replace(path, f"export {fmt}")) from None
            with open(path, "rb") as f:
                return f.read()

    def _screenshot(self) -> bytes:
        from PIL import Image

        self._sync()
        if self._stale or self._acc is None:  # (the next frame renders it again, at 1 spp)
            if self._view is None:
                raise RuntimeError("no scene loaded yet")
            self._acc = self._image(self._view.render(), self._loaded[0])
            self._acc_spp = 1
        buf = io.BytesIO()
        Image.fromarray(self._display(), "RGB").save(buf, "PNG")
        return buf.getvalue()

    def _compare(self) -> dict:
        from ..compare import compare

        self._sync()
        with tempfile.TemporaryDirectory(prefix="sdfcsg-compare-") as tmp:
            sheet = os.path.join(tmp, "sheet.png")
            body = self._scene.body
            lo, hi = (np.asarray(v, dtype=np.float64) for v in body.bounds())
            extent = float(np.max(hi - lo)) if np.all(np.isfinite(hi - lo)) and np.all(hi > lo) else 2.0
            report = compare(body, sheet=sheet, edge_length=COMPARE_EDGE_FRACTION * extent)
            out = _plain_json(report.to_dict())
            out.pop("sheet", None)
            if os.path.exists(sheet):
                with open(sheet, "rb") as f:
                    out["sheet_png"] = f.read()
            else:
                out["sheet_png"] = None
        return out

    def _fit(self, targets, keys, iterations, lr, on_progress) -> dict:
        from ..camera import Camera
        from ..fit import fit, plain_value
        from ..scene import Scene

        self._sync()
        body = self._scene.body
        params = body.params()
        for k in keys:
            if k not in params:
                raise KeyError(f"{k!r}: no such parameter (have {sorted(params)})")
        start = {k: (self._values[k] if self._values.get(k) is not None else plain_value(params[k])) for k in keys}
        scene = Scene(body=body, camera=self._scene.camera, lights=self._scene.lights,
                      background=self._scene.background, extra_shapes=dict(self._scene.extra_shapes))
        views = [(None if cam is None else Camera(**cam), img) for cam, img in targets]
        history: list[float] = []
        best = {"loss": math.inf, "values": dict(start)}
        prev = [dict(start)]

        def callback(it, loss, values):
            history.append(float(loss))
            if loss < best["loss"]:  # ``loss`` is that of the values before this step
                best["loss"], best["values"] = float(loss), dict(prev[0])
            prev[0] = dict(values)
            if on_progress is not None:
                try:
                    on_progress(it, float(loss), dict(values))
                except Exception as e:
                    self._set_error(RuntimeError(f"on_progress: {type(e).__name__}: {e}"), None)
            try:
                self._fit_frame(values)
            except Exception as e:  # (a frame that failed is no reason to end the fit)
                self._set_error(e, None)
            if self._fit_stop.is_set() or self._closed:
                raise _FitStopped()

        stopped = False
        try:
            fit(scene, views, keys, iterations=iterations, lr=lr, progress=False, callback=callback)
        except _FitStopped:
            stopped = True
        finally:
            self._restore_values()
        if not history:
            best["values"] = dict(start)
        return {"values": best["values"], "loss": history, "stopped": stopped}

    def _fit_frame(self, values) -> None:
        """A frame of the viewer's body with the fit's current values, unless one is in flight."""
        with self._cond:
            busy = self._in_flight is not None
            cam = self._pending_camera
            self._pending_camera = None
        if cam is not None and self._params is not None:
            self._inputs = max(self._inputs, cam[2])
            self._write_camera(cam[0])
        if busy:
            return
        t0 = time.perf_counter()
        self._scene.body.set_params(values)
        self._values.update(values)
        img = self._image(self._view.render(), self._loaded[0])
        self._acc, self._acc_spp = img, 1
        self._emit(1e3 * (time.perf_counter() - t0), False, None)

    def _restore_values(self) -> None:
        """After a fit: the document's values back on the body (the next frame shows them)."""
        self._values = {k: None for k in self._values}  # every value differs: all set again
        with self._cond:
            if self._pending_doc is None and self._last_doc is not None:
                self._pending_doc = self._last_doc
            self._cond.notify_all()

