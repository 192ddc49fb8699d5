"""The editor's warm-up helper (sdfcsg.editor.warmup): a new structure's inlined kernels compiled
in another process, so that the editor's switch to them compiles nothing."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sdfcsg.editor.frames import REFINE_SPP, pass_counts
from sdfcsg.editor.warmup import MAX_STARTS, Warmup

# A viewer with the warm-up on an empty kernel cache (its own process: the cache folder is read
# when Dr.Jit starts). After the helper reports, an edit and the refinement passes must compile
# no kernel in the editor's process and load at least one from the disk cache, which only the
# helper can have filled.
END_TO_END = textwrap.dedent("""
    import json, sys, threading
    import numpy as np
    import drjit as dr
    import sdfcsg as sc
    from sdfcsg.editor.viewer import Viewer

    rng = np.random.default_rng(11)
    parts = [sc.sphere(0.3, center=tuple(float(x) for x in rng.uniform(-1, 1, 3))) for _ in range(5)]
    parts += [sc.box((0.4, 0.3, 0.2), center=tuple(float(x) for x in rng.uniform(-1, 1, 3))) for _ in range(4)]
    body = sc.union(*parts) - sc.sphere(0.5)
    doc = sc.scene_to_dict(sc.Scene(body))
    frames, cond = [], threading.Condition()

    def on_frame(f):
        with cond:
            frames.append(f)
            cond.notify_all()
        v.ack(f.id)

    def wait(pred):
        with cond:
            assert cond.wait_for(lambda: any(pred(f) for f in frames), timeout=300), [f.version for f in frames]

    def plain(x):
        a = np.asarray(x, dtype=np.float64).ravel()
        return float(a[0]) if a.size == 1 else a.tolist()

    v = Viewer(on_frame, resolution=(64, 48), max_spp=8, warmup=True)
    v.job(lambda: dr.set_flag(dr.JitFlag.KernelHistory, True)).result()
    values = v.job(lambda: {k: plain(x) for k, x in sc.scene_from_dict(doc).body.params().items()}).result()
    v.submit(doc, 1, 1, values)
    wait(lambda f: f.version == 1)
    ready = v.warm_ready(timeout=300)
    failures = {str(k): e for k, e in v.warmup.failures.items()}
    wait(lambda f: f.final)
    v.job(lambda: dr.kernel_history()).result()  # (cleared: from here on, the inlined frames)
    values = dict(values)
    key = next(k for k in values if k.endswith("radius"))
    values[key] = values[key] * 1.1
    v.submit(doc, 2, 1, values)
    wait(lambda f: f.version == 2 and f.final)
    hist = v.job(lambda: [(bool(k["cache_hit"]), bool(k["cache_disk"])) for k in dr.kernel_history()
                          if k["type"] == dr.KernelType.JIT]).result()
    errors = [f.error for f in frames if f.error]
    v.close()
    print(json.dumps({"ready": ready, "failures": failures, "kernels": hist, "errors": errors}))
""")


def test_the_switch_to_the_inlined_kernels_compiles_nothing_in_the_editor(tmp_path):
    env = {**os.environ, "DRJIT_CACHE_DIR": str(tmp_path / "kernels")}
    out = subprocess.run([sys.executable, "-c", END_TO_END], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["ready"], res["failures"]
    assert res["errors"] == []
    kernels = res["kernels"]
    assert kernels, "no kernel ran after the edit"
    assert all(hit for hit, _ in kernels), kernels  # nothing compiled here
    assert any(disk for _, disk in kernels), kernels  # the helper's compiles, from the disk cache


def test_a_failed_job_is_reported_and_leaves_the_key_not_ready(tmp_path):
    w = Warmup()
    try:
        scene = {"format": "sdfcsg-scene", "version": 1, "body": {"type": "no-such-primitive"}}
        w.submit("bad", {"scene": scene, "base": str(tmp_path), "allow_paths": [], "camera": {}, "resolution": [64, 48],
                         "aov": None, "integrator": None, "passes": [1]})
        assert w.wait("bad", timeout=300) is False
        assert "no-such-primitive" in w.failures["bad"]
        assert not w.ready("bad") and not w.stopped
    finally:
        w.close()
    assert w.stopped


FAKE_HELPER = textwrap.dedent("""
    import json, sys, time
    for line in sys.stdin:
        req = json.loads(line)
        time.sleep(req.get("sleep", 0))
        print(json.dumps({"id": req["id"], "ok": req.get("ok", True), "error": "refused", "seconds": 0.5}), flush=True)
""")


def test_the_latest_waiting_job_replaces_older_ones():
    w = Warmup(command=[sys.executable, "-c", FAKE_HELPER])
    try:
        w.submit("a", {"sleep": 1.0})  # in the helper
        w.submit("b", {})  # waits ...
        w.submit("c", {})  # ... and is replaced
        assert w.wait("c", timeout=60)
        assert w.ready("a") and not w.ready("b") and "b" not in w.failures
        assert w.seconds["c"] == pytest.approx(0.5)
        w.submit("d", {"ok": False})
        assert not w.wait("d", timeout=60) and w.failures["d"] == "refused"
        w.submit("a", {"ok": False})  # a ready key: nothing to do
        assert w.ready("a")
    finally:
        w.close()


def test_a_helper_that_dies_fails_its_job_and_is_restarted_a_few_times():
    w = Warmup(command=[sys.executable, "-c", "import sys; sys.stdin.readline(); sys.exit(3)"])
    try:
        for i in range(MAX_STARTS):
            w.submit(i, {})
            assert not w.wait(i, timeout=60)
            assert "status 3" in w.failures[i]
        assert w.stopped
        w.submit("late", {})  # no helper is started any more: the key stays not ready
        assert not w.wait("late", timeout=0.5)
    finally:
        w.close()


def test_skipped_keys_are_not_waited_for():
    w = Warmup(command=[sys.executable, "-c", FAKE_HELPER])
    try:
        w.skip("big", "300 primitives: the frames stay on the tape")
        assert not w.wait("big", timeout=60) and "tape" in w.failures["big"]
        assert w._proc is None  # (no helper started for it)
    finally:
        w.close()


def test_a_body_too_large_for_the_inlined_kernels_is_not_warmed_up():
    import sdfcsg as sc
    from sdfcsg.editor.viewer import Viewer
    from sdfcsg.integrators.frame import EvaluatorPolicy

    rng = np.random.default_rng(2)
    body = sc.union(*[sc.sphere(0.05, center=tuple(float(x) for x in rng.uniform(-1, 1, 3)))
                      for _ in range(EvaluatorPolicy.TAPE_ATOMS + 1)])
    doc = sc.scene_to_dict(sc.Scene(body))
    frames = []
    v = Viewer(lambda f: (frames.append(f), v.ack(f.id)), resolution=(64, 48), max_spp=2, warmup=True)
    try:
        v.submit(doc, 1, 1, v.job(lambda: {}).result())
        assert v.warm_ready(timeout=300) is False
        assert "stay on the tape" in next(iter(v.warmup.failures.values()))
        assert v.warmup._proc is None
    finally:
        v.close()


@pytest.mark.parametrize("max_spp", [1, 2, 3, 7, 16, 64])
def test_pass_counts_cover_every_refinement_pass(max_spp):
    # Every pass count the viewer runs to max_spp: whole passes of REFINE_SPP or of half as many
    # (from any pass on: once one was slow, while the frames are on the tape), after the 1-spp
    # frame of a change.
    counts = set(pass_counts(max_spp))
    rng = np.random.default_rng(max_spp)
    for _ in range(50):
        n, p = 1, REFINE_SPP
        while n < max_spp:
            if n == 1 and max_spp >= p:
                n = 0
            k = min(p, max_spp - n)
            assert k in counts
            n += k
            if rng.random() < 0.3:  # (a slow pass; the tape, or no longer)
                p = REFINE_SPP // 2 if p == REFINE_SPP else REFINE_SPP
    if max_spp % REFINE_SPP == 0:
        assert counts == {REFINE_SPP, REFINE_SPP // 2}  # (no odd remainder to compile)


def test_watch_parent_calls_back_once_the_parent_is_gone():
    import threading

    from sdfcsg.editor.warmup import watch_parent

    gone, stays, stop = threading.Event(), threading.Event(), threading.Event()
    watching = watch_parent(os.getppid(), stays.set, poll=0.01, stop=stop)
    watch_parent(-1, gone.set, poll=0.01)  # (no process has that id: a parent that is gone)
    assert gone.wait(10)
    assert not stays.wait(0.2)
    stop.set()  # (no thread of the test run polls on)
    watching.join(5)
    assert not watching.is_alive() and not stays.is_set()


ORPHAN = textwrap.dedent("""
    import os, subprocess, sys
    from sdfcsg.editor.warmup import PARENT_ENV
    r, w = os.pipe()
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    helper = subprocess.Popen([sys.executable, "-m", "sdfcsg.editor.warmup"], stdin=r,
                              env={**os.environ, PARENT_ENV: str(os.getpid())}, **quiet)
    # As Warmup starts it (PARENT_ENV: this process), but another process keeps its stdin open:
    # only the loss of its parent can end it.
    holder = subprocess.Popen(["sleep", "120"], pass_fds=(w,), start_new_session=True, **quiet)
    print(helper.pid, holder.pid, flush=True)
    os._exit(0)  # (the editor killed: no close, no end of input)
""")


def test_the_helper_exits_when_its_editor_dies():
    import time

    out = subprocess.run([sys.executable, "-c", ORPHAN], capture_output=True, text=True, timeout=60)
    helper, holder = (int(x) for x in out.stdout.split())
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            try:
                with open(f"/proc/{helper}/stat") as f:
                    if f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X"):  # (exited, not reaped yet)
                        break
            except FileNotFoundError:
                break
            time.sleep(0.1)
        else:
            pytest.fail("the helper outlived its editor by a minute")
    finally:
        for pid in (holder, helper):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass


def test_viewer_warmup_must_be_true_or_false():
    from sdfcsg.editor.viewer import Viewer

    for bad in ("yes", 1, None):
        with pytest.raises(TypeError, match="warmup"):
            Viewer(lambda f: None, warmup=bad)
