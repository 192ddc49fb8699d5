"""The viewer's frames: the image after a change at 1 spp, refinement passes at rest, the 8-bit
sRGB display image and its JPEG, and the delivery of one frame at a time (a part of
:class:`.viewer.Viewer`, run on its worker thread)."""

from __future__ import annotations

import contextlib
import functools
import io
import time
from dataclasses import dataclass

import numpy as np

#: Samples per refinement pass at rest (few distinct counts: each is a frozen recording) ...
REFINE_SPP = 4
#: ... halved (down to 2: each frame costs its encoding too) while a pass takes longer than
#: this, since a change waits for the pass under way (a kernel cannot be interrupted).
PASS_BUDGET_MS = 40.0
JPEG_QUALITY = 85


def pass_counts(max_spp: int) -> tuple:
    """The sample counts of the refinement passes to ``max_spp`` (each its own recording and
    kernels): whole passes of :data:`REFINE_SPP`, or of half as many (once a pass was slow, or
    while the frames are on the tape), and the remainder."""
    counts, seen = set(), set()
    todo = [(1, REFINE_SPP), (1, REFINE_SPP // 2)]  # (after a change: the 1-spp frame)
    while todo:
        n, p = todo.pop()
        if (n, p) in seen or n >= max_spp:
            continue
        seen.add((n, p))
        if n == 1 and max_spp >= p:
            n = 0
        k = min(p, max_spp - n)
        counts.add(k)
        todo += [(n + k, REFINE_SPP), (n + k, REFINE_SPP // 2)]
    return tuple(sorted(counts, reverse=True))


@dataclass
class Frame:
    """One rendered frame. ``version``: the document version it shows; ``spp``: samples averaged
    so far; ``render_ms``: time from taking the change to the image (edit, reload, render; not
    the JPEG encoding); ``compiled``: this frame needed a new scene (a new kernel); ``final``:
    refinement reached ``max_spp``; ``inputs``: the last input sequence number it reflects;
    ``error``: the message of a submitted document or change that was refused (the frame then
    shows the previous state), else None."""

    id: int
    version: int
    spp: int
    width: int
    height: int
    aov: str | None
    jpeg: bytes
    render_ms: float
    compiled: bool
    final: bool
    inputs: int
    error: str | None = None


_LUT_SIZE = 1 << 14


@functools.cache
def _srgb_lut() -> np.ndarray:
    """8-bit ``srgb_encode`` of :data:`_LUT_SIZE` steps of [0, 1]: a table look-up per pixel
    instead of a power per channel (a step is 0.2 of an 8-bit level at most, at the steep start
    of the curve)."""
    from ..images import srgb_encode

    return np.round(srgb_encode(np.linspace(0.0, 1.0, _LUT_SIZE)) * 255.0).astype(np.uint8)


class FrameLoop:
    """Rendering and sending frames, for :class:`.viewer.Viewer`."""

    def _step(self) -> None:
        """One frame: the pending changes at 1 spp through the EditView, else a refinement pass."""

        t0 = time.perf_counter()
        changed, compiled, error = self._apply()
        if self._stale:
            changed, compiled = True, compiled or self._stale_compiled
            self._stale = self._stale_compiled = False
        if self._view is None:
            self._set_status(compiling=False)
            return
        with self._deep():
            self._render(changed, error)
        render_ms = 1e3 * (time.perf_counter() - t0)
        self._set_status(compiling=False, spp=self._acc_spp)
        with self._cond:
            if changed:  # the refinement delay counts from the change's frame (a slow frame is no pause)
                self._last_input = max(self._last_input, time.monotonic())
        self._emit(render_ms, compiled, None if error is None else str(error))
        if self._warm_wanted is not None:  # (after the new structure's first frame is out)
            self._request_warmup()

    def _render(self, changed: bool, error) -> None:
        """The image after a change at 1 spp, else the next refinement pass (into ``_acc``)."""
        from ..frozen import render_frame

        aov = self._loaded[0]
        if changed or self._acc is None:
            img = self._image(self._view.render(), aov)
            self._acc, self._acc_spp = img, 1
        elif error is None and self._took:
            pass  # a change that changed nothing (the same values): the image so far, new version
        elif error is None:
            # Passes of _pass_spp samples, new seeds each, averaged with the image so far.
            n = self._acc_spp
            # While the frames are on the tape (a warm-up under way: passes several times slower),
            # passes of half as many samples: a change waits for the pass under way.
            ready = self._view.ready
            size = self._pass_spp if ready is None or ready(self._scene.body) else min(self._pass_spp, REFINE_SPP // 2)
            if n == 1 and self.max_spp >= size:
                n = 0  # replaced by the first pass: whole passes to max_spp (few distinct counts)
            k = min(size, self.max_spp - n)
            t1 = time.perf_counter()
            with self._pass_frames():
                img = self._image(render_frame(self._mi_scene, spp=k, seed=1 + n), aov)  # (seed 0: the 1-spp frame)
            slow = 1e3 * (time.perf_counter() - t1) > PASS_BUDGET_MS
            if slow and k == self._pass_spp > 2 and k in self._passes:  # (a first pass records)
                self._pass_spp //= 2
            self._passes.add(k)
            self._acc = img if n == 0 else (self._acc * n + img * k) / (n + k)
            self._acc_spp = n + k

    def _pass_frames(self):
        """With a warm-up: refinement passes are frames of the edit loop too (the tape until the
        inlined kernels are compiled elsewhere), else the integrator's own choice."""
        if self._view.ready is None:
            return contextlib.nullcontext()
        return self._mi_scene.integrator().interactive_frames(self._view.ready)

    def _image(self, tensor, aov) -> np.ndarray:
        from ..render import AOVS

        arr = np.array(tensor, dtype=np.float32)
        return arr[..., 3:3 + AOVS[aov]] if aov else arr[..., :3]

    def _display(self) -> np.ndarray:
        """The image so far as H x W x 3 8-bit sRGB (AOVs as ``aov_for_display`` maps them)."""
        from ..render import aov_for_display

        shown, srgb = aov_for_display(self._acc, self._loaded[0])
        idx = (np.clip(shown, 0.0, 1.0) * (_LUT_SIZE - 1) + 0.5).astype(np.uint16)
        u8 = _srgb_lut()[idx] if srgb else np.round(idx * (255.0 / (_LUT_SIZE - 1))).astype(np.uint8)
        if u8.shape[2] == 1:
            u8 = np.repeat(u8, 3, axis=2)
        return np.ascontiguousarray(u8[..., :3])

    def _emit(self, render_ms: float, compiled: bool, error: str | None) -> None:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(self._display(), "RGB").save(buf, "JPEG", quality=JPEG_QUALITY)
        h, w = self._acc.shape[:2]
        frame = Frame(id=0, version=self._version, spp=self._acc_spp, width=w, height=h,
                      aov=self._loaded[0], jpeg=buf.getvalue(), render_ms=render_ms, compiled=compiled,
                      final=self._acc_spp >= self.max_spp, inputs=self._inputs, error=error)
        with self._cond:
            if self._in_flight is not None:  # the newest frame waits for the ack (a held one is replaced)
                if self._held is not None:
                    frame.compiled = frame.compiled or self._held.compiled
                    frame.error = frame.error or self._held.error
                self._held = frame
                return
            self._held = None
        self._deliver(frame)

    def _deliver(self, frame: Frame) -> None:
        """``on_frame(frame)`` with the next id; it is in flight until its ack."""
        with self._cond:
            self._frame_id += 1
            frame.id = self._frame_id
            self._in_flight = frame.id  # before on_frame, which may ack at once
        try:
            self._on_frame(frame)
        except Exception as e:  # not delivered: no ack will come
            with self._cond:
                if self._in_flight == frame.id:
                    self._in_flight = None
            self._set_error(RuntimeError(f"on_frame: {type(e).__name__}: {e}"), None)
