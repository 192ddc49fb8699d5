"""The inlined kernels of a shown scene, compiled in a helper process so that the editor never
waits for LLVM.

A new structure's frames are traced by the structure-independent tape, which needs no compile
(``sdfcsg.integrators.frame.EvaluatorPolicy``). The faster inlined kernels of that structure take
seconds to compile (minutes on AVX2 CPUs for large bodies), and Dr.Jit holds its lock while it
compiles: compiled in the editor's process, they stop every frame for that long. So a helper
process (``python -m sdfcsg.editor.warmup``, one per :class:`Warmup`, started at the first job)
loads the same scene from the same values and renders the frames the editor renders (an edit
view's full and incremental frames, the refinement passes) with the inlined kernels, which puts
them in Dr.Jit's kernel cache on disk. Once it reports back, :meth:`Warmup.ready` is true for the
job's key and the editor's frames switch to the inlined kernels, loading them from the cache in
milliseconds.

The editor pins the inlined kernels' literals (pruning cutoffs, the reach of AO and shadows)
from the values it sends (``SphereTracer.pin_inlined``), so that later value edits do not make
its kernels differ from the helper's. A job that fails, or a helper that dies, leaves the key not
ready: the frames stay on the tape (slower, never paused). Jobs are the editor's own scenes,
already checked; the latest job waiting replaces an older one.

Protocol: one JSON object per line. Requests on the helper's stdin ``{"id", "scene", "base",
"allow_paths", "camera", "resolution", "aov", "integrator", "passes"}``; replies on its stdout
``{"id", "ok", "seconds", "error"}``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections import OrderedDict

#: Keys remembered as ready (the oldest beyond it are forgotten: those scenes warm up again).
READY_KEYS = 64
#: Helper processes started by one Warmup: after this many have died, it stops (frames stay on the tape).
MAX_STARTS = 3


class Warmup:
    """Warm-up jobs for a helper process (see the module doc). Thread-safe.

    ``command``: the helper's argv (default: this Python, ``-m sdfcsg.editor.warmup``); it
    inherits the environment, so the kernel cache (``DRJIT_CACHE_DIR``) is the editor's."""

    def __init__(self, command=None):
        self.command = list(command) if command is not None else [sys.executable, "-m", "sdfcsg.editor.warmup"]
        self._cond = threading.Condition()
        self._ready: OrderedDict = OrderedDict()
        self._pending = None  # (key, job) not yet sent
        self._busy = None  # (id, key) in the helper
        self._ids = 0
        self._proc = None
        self._starts = 0
        self._closed = False
        #: key -> the helper's error message for the last failed job of that key.
        self.failures: dict = {}
        #: key -> seconds the helper took for the job (loading, compiling, rendering).
        self.seconds: dict = {}

    def submit(self, key, job: dict) -> None:
        """Warm up ``job`` (the request fields but ``id``) under the hashable ``key``; replaces a
        job still waiting. Nothing happens for a key already ready or in the helper."""
        with self._cond:
            if self._closed or key in self._ready or (self._busy is not None and self._busy[1] == key):
                return
            self._pending = (key, job)
            self.failures.pop(key, None)
            self._send()

    def skip(self, key, why: str) -> None:
        """Record that ``key`` is not warmed up (``why``: e.g. its body stays on the tape), so
        that :meth:`wait` returns for it."""
        with self._cond:
            self.failures[key] = str(why)
            self._cond.notify_all()

    def ready(self, key) -> bool:
        """Whether the helper has compiled the kernels of ``key``'s job."""
        with self._cond:
            return key in self._ready

    def wait(self, key, timeout: float | None = None) -> bool:
        """Block until ``key`` is ready, its job failed, or ``timeout`` seconds passed; returns :meth:`ready`."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while key not in self._ready and key not in self.failures and not self._closed:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    break
                self._cond.wait(left)
            return key in self._ready

    @property
    def stopped(self) -> bool:
        """True after :meth:`close` or once :data:`MAX_STARTS` helpers have died."""
        with self._cond:
            return self._closed or (self._proc is None and self._starts >= MAX_STARTS)

    def close(self) -> None:
        """Stop the helper (a job under way is abandoned)."""
        with self._cond:
            self._closed = True
            proc, self._proc = self._proc, None
            self._cond.notify_all()
        if proc is not None:  # (a compile under way is of no use now)
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    # -- internals (under _cond) ------------------------------------------------------------------
    def _send(self) -> None:
        if self._busy is not None or self._pending is None or self._closed:
            return
        if self._proc is None and not self._start():
            return
        key, job = self._pending
        self._pending = None
        self._ids += 1
        self._busy = (self._ids, key)
        try:
            self._proc.stdin.write(json.dumps({"id": self._ids, **job}) + "\n")
            self._proc.stdin.flush()
        except (OSError, ValueError):  # the helper died: its reader thread reports it
            pass

    def _start(self) -> bool:
        if self._starts >= MAX_STARTS:
            return False
        self._starts += 1
        try:
            proc = subprocess.Popen(self.command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                    bufsize=1, start_new_session=True,
                                    env={**os.environ, PARENT_ENV: str(os.getpid())})
        except OSError as e:
            self.failures[None] = f"the warm-up helper did not start: {e}"
            return False
        self._proc = proc
        threading.Thread(target=self._read, args=(proc,), name="sdfcsg-warmup", daemon=True).start()
        return True

    def _read(self, proc) -> None:
        for line in proc.stdout:
            reply = _message(line)
            if reply is None:
                continue
            rid = reply["id"]
            with self._cond:
                if self._busy is None or self._busy[0] != rid:
                    continue
                key = self._busy[1]
                self._busy = None
                if reply.get("ok"):
                    self._ready[key] = True
                    self._ready.move_to_end(key)
                    while len(self._ready) > READY_KEYS:
                        self._ready.popitem(last=False)
                    self.failures.pop(key, None)
                    self.seconds[key] = float(reply.get("seconds", 0.0))
                else:
                    self.failures[key] = str(reply.get("error"))
                self._cond.notify_all()
                self._send()
        proc.wait()
        with self._cond:  # the helper is gone: its job failed; the next job starts another
            if self._proc is proc:
                self._proc = None
                if self._busy is not None:
                    self.failures[self._busy[1]] = f"the warm-up helper exited with status {proc.returncode}"
                    self._busy = None
                self._cond.notify_all()
                self._send()


def _message(line: str) -> dict | None:
    """One line of the protocol as a dict with an ``"id"``, or None for anything else (a line a
    library printed, a broken one): skipped by either side."""
    try:
        msg = json.loads(line)
    except ValueError:
        return None
    return msg if isinstance(msg, dict) and "id" in msg else None


def job(scene, *, base, allow_paths, camera: dict, resolution, aov, integrator, passes) -> dict:
    """The request fields of a warm-up of ``scene`` (an ``sdfcsg.Scene``) as the viewer loads it."""
    from ..scene import scene_to_dict

    return {"scene": scene_to_dict(scene, base), "base": base, "allow_paths": list(allow_paths),
            "camera": dict(camera), "resolution": list(resolution), "aov": aov,
            "integrator": None if integrator is None else dict(integrator), "passes": list(passes)}


def run_job(req: dict) -> None:
    """Load the request's scene with the inlined kernels and render what the viewer renders of it."""
    import numpy as np

    from ..camera import Camera
    from ..frozen import render_frame
    from ..incremental import EditView
    from ..render import load_dict, scene_dict
    from ..scene import scene_from_dict

    scene = scene_from_dict(req["scene"], req["base"], tuple(req["allow_paths"]))
    integ = dict(req["integrator"] or {})
    integ["evaluator"] = "inlined"
    ms = load_dict(scene_dict(scene, camera=Camera(**req["camera"]), resolution=tuple(req["resolution"]), spp=1,
                              aov=req["aov"], integrator=integ))
    view = EditView(ms)
    np.asarray(view.render())
    # An incremental frame: one part's parameter nudged (a slider's drag), then put back.
    def plain(x):
        return float(x[0]) if x.size == 1 else x.tolist()

    body = scene.body
    for k, v in body.params().items():
        a = np.asarray(v, dtype=np.float64).ravel()
        if a.size and np.all(np.isfinite(a)):
            body.set_params({k: plain(a * (1 + 1e-6) + 1e-6)})
            np.asarray(view.render())
            body.set_params({k: plain(a)})
            break
    for i, spp in enumerate(req["passes"]):
        np.asarray(render_frame(ms, spp=int(spp), seed=1 + i))


#: Seconds between the helper's checks that the editor that started it is still there.
PARENT_POLL_S = 0.5
#: The environment variable that gives the helper the editor's process id (its parent's, unless
#: the editor died before the helper looked).
PARENT_ENV = "SDFCSG_WARMUP_PARENT"


def watch_parent(parent: int, on_gone, poll: float = PARENT_POLL_S, stop=None) -> threading.Thread:
    """A daemon thread that calls ``on_gone()`` once this process's parent is no longer ``parent``
    (the editor died or was killed: the helper is reparented). Between jobs the helper also sees
    its stdin close; during a job (a compile can take minutes) only this notices. ``stop``: a
    ``threading.Event`` that ends the watch without the call."""
    stop = threading.Event() if stop is None else stop

    def run():
        while os.getppid() == parent:
            if stop.wait(poll):
                return
        on_gone()

    t = threading.Thread(target=run, name="sdfcsg-warmup-parent", daemon=True)
    t.start()
    return t


def main() -> int:
    """The helper: requests on stdin, replies on stdout (see the module doc)."""
    try:
        parent = int(os.environ.get(PARENT_ENV, ""))
    except ValueError:
        parent = os.getppid()
    watch_parent(parent, lambda: os._exit(0))
    out = os.fdopen(os.dup(sys.stdout.fileno()), "w", buffering=1)
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # (anything else printed goes to stderr)
    from .. import render  # noqa: F401  (picks libLLVM and the variant)

    # The editor's frames come first. (Not fewer threads: Dr.Jit's scatter-add reductions
    # depend on the thread count, and so would the kernels.)
    try:
        os.nice(10)
    except OSError:
        pass
    for line in sys.stdin:
        req = _message(line)
        if req is None:
            continue
        rid = req["id"]
        t0 = time.perf_counter()
        try:
            run_job(req)
            reply = {"id": rid, "ok": True, "seconds": time.perf_counter() - t0}
        except Exception as e:  # reported; the helper goes on with the next job
            reply = {"id": rid, "ok": False, "error": f"{type(e).__name__}: {e}"}
        try:
            out.write(json.dumps(reply) + "\n")
            out.flush()
        except BrokenPipeError:  # the editor is gone
            return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
