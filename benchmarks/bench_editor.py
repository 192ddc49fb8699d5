"""The editor's latencies, measured in the page: ``sdfcsg edit`` in a subprocess, Debian's chromium
driven by Playwright, times taken from the page's own performance marks (input event ->
the frame that reflects it drawn on the viewport canvas).

    python benchmarks/bench_editor.py [--write-results | --json PATH] [--quick]

Measured (targets of issue 19 side by side):

* parameter edit, N=8 (``bench_perf.make_body``), 512x384: a primitive's centre typed into its
  field (change event) -> first frame showing it; median and 95th percentile; ``edit_*``: each
  edit once the image has refined (the renderer idle, as when a value is typed), ``edit_busy_*``:
  the next edit 60 ms after the previous frame, while refinement passes run;
* orbit drag at N=8 and N=64: pointer events made in the page once per animation frame (about
  60 Hz, as a mouse gives them) for a few seconds, after a short warm-up drag; frames displayed
  per second during the drag;
* structural edit: "Add primitive" to the N=8 scene -> its first frame (a new kernel); the first
  add of the process and the median of the later ones (add, undo, add... the same kernels);
* ``sdfcsg edit examples/holes.json`` -> first frame in an already open browser: with an empty
  Dr.Jit kernel cache (``open_cold``, a first run) and the second run on that cache.

Every ``sdfcsg edit`` here runs on a kernel cache of its own, new at the start of the benchmark.

Results go to ``benchmarks/output/results.json`` under ``"editor"`` (``--write-results``: the
tracked ``benchmarks/results.json``, other keys kept).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

# isort: off
import sdfcsg as sc  # first: picks libLLVM before drjit loads
# isort: on

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))
from bench_perf import cpu_info, make_body, results_path, simd_name, write_results  # noqa: E402
from editor_browser import CHROMIUM_ARGS, chromium_path, start_editor, stop_editor  # noqa: E402

TARGETS = {"edit_median_ms": 50.0, "edit_p95_ms": 100.0, "edit_busy_median_ms": 50.0, "edit_busy_p95_ms": 100.0,
           "orbit_fps_n8": 20.0, "orbit_fps_n64": 10.0,
           "add_first_frame_ms": 300.0, "open_to_first_frame_s": 2.0, "open_cold_to_first_frame_s": 2.0}
HIGHER_IS_BETTER = {"orbit_fps_n8", "orbit_fps_n64"}
#: Why a target can be missed (printed next to a miss).
NOTES = {
    "edit_busy": "the edit waits for the refinement pass under way (one kernel launch of several spp, not "
                 "interruptible) and for that pass's frame to reach the page",
    "edit": "the frame needs the 1-spp EditView render, the JPEG encoding and the page's decode; on 2 shared "
            "cores chromium's software compositing competes with the renderer",
    "orbit": "each frame re-traces every pixel at 1 spp and the next frame waits for the page's ack; the "
             "renderer's frame time sets the rate",
    "add": "a new tree is a new kernel: an LLVM compile of the scene on an empty kernel cache (issue 19 notes "
           "another issue removes that cost)",
    "open": "process start, imports, Mitsuba's variant, the scene's first kernel compile",
}


def start(scene: str, res: str = "512x384", cache: str | None = None):
    """``sdfcsg edit`` in a subprocess: ``(process, url, start time)``; ``cache``: its Dr.Jit kernel
    cache folder (``DRJIT_CACHE_DIR``, as bench_perf's *first*): a fresh one makes every kernel a
    first compile."""
    t0 = time.perf_counter()
    proc, url = start_editor(scene, "--res", res, timeout=600, env={"DRJIT_CACHE_DIR": cache} if cache else None)
    return proc, url, t0


def open_page(browser, url):
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(url)
    page.wait_for_function("window.sdfcsgEditor && window.sdfcsgEditor.frames > 0 && window.sdfcsgEditor.state",
                           timeout=300_000)
    return page


def settle(page, timeout=300_000) -> None:
    page.wait_for_function("window.sdfcsgEditor.lastFrame && window.sdfcsgEditor.lastFrame.final", timeout=timeout)


def first_primitive_path(page):
    return page.evaluate("""() => {
        const prims = window.sdfcsgEditor.state.catalogue.primitives;
        const walk = (n) => prims.includes(n.type) ? n.path : (n.children || []).map(walk).find(p => p);
        return walk(window.sdfcsgEditor.state.tree);
    }""")


def measures(page, kind: str, since: float) -> list[dict]:
    return page.evaluate("([k, t]) => window.sdfcsgEditor.measures.filter(m => m.kind === k && m.t > t)", [kind, since])


def now(page) -> float:
    return page.evaluate("performance.now()")


def bench_edit(page, repeats: int, rest: bool = False) -> dict:
    page.evaluate("(p) => window.sdfcsgEditor.send('select', {path: p})", first_primitive_path(page))
    page.wait_for_function("window.sdfcsgEditor.state.selection !== null")
    key = page.evaluate("window.sdfcsgEditor.state.params.find(p => p.name === 'center').key")
    field = page.get_by_label(f"{key}.x", exact=True)
    x0 = float(field.input_value())
    settle(page)
    t_start = now(page)
    for i in range(repeats):
        done = len(measures(page, "edit", t_start))
        field.fill(f"{x0 + (0.02 if i % 2 == 0 else 0.0):.4f}")
        field.press("Enter")
        page.wait_for_function("([t, n]) => window.sdfcsgEditor.measures.filter(m => m.kind === 'edit' && m.t > t)"
                               ".length > n", arg=[t_start, done], timeout=60_000)
        if rest:
            settle(page)  # refinement finished: the renderer is idle when the edit comes
        else:
            page.wait_for_timeout(60)  # the next edit soon after the frame, while refinement runs
    ms = sorted(m["ms"] for m in measures(page, "edit", t_start))
    p95 = ms[min(len(ms) - 1, int(round(0.95 * (len(ms) - 1))))]
    pre = "edit_" if rest else "edit_busy_"
    return {pre + "key": key, pre + "count": len(ms), pre + "median_ms": statistics.median(ms), pre + "p95_ms": p95}


ORBIT_JS = """([seconds]) => new Promise((done) => {
    // Pointer events at the display's rate (one per animation frame, as a mouse drag gives them),
    // made in the page: a Playwright round trip per move would limit the input to ~15 Hz here.
    const c = document.getElementById("viewport"), r = c.getBoundingClientRect();
    const x0 = r.left + r.width / 2, y0 = r.top + r.height / 2;
    const ev = (type, x, y) => c.dispatchEvent(new PointerEvent(type, {clientX: x, clientY: y, button: 0,
        buttons: type === "pointerup" ? 0 : 1, pointerId: 7, bubbles: true}));
    ev("pointerdown", x0, y0);
    const t0 = performance.now(), f0 = window.sdfcsgEditor.frames;
    let i = 0;
    const step = () => {
        const t = performance.now();
        if (t - t0 >= seconds * 1000) {
            const f1 = window.sdfcsgEditor.frames;
            ev("pointerup", x0, y0);
            done({frames: f1 - f0, seconds: (t - t0) / 1000, moves: i});
            return;
        }
        i += 1;
        ev("pointermove", x0 + 150 * Math.sin(i / 40), y0 + 20 * Math.sin(i / 97));
        requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
})"""


def bench_orbit(page, seconds: float) -> dict:
    """Displayed frames per second while orbiting (after a short warm-up drag: its first frame
    may build the full-frame kernel)."""
    settle(page)
    page.evaluate(ORBIT_JS, [0.5])
    settle(page)
    r = page.evaluate(ORBIT_JS, [seconds])
    return {"fps": r["frames"] / r["seconds"], "input_hz": r["moves"] / r["seconds"]}


def bench_add(page, repeats: int) -> dict:
    settle(page)
    page.evaluate("window.sdfcsgEditor.send('select', {path: null})")
    out = []
    for _ in range(repeats):
        t = now(page)
        v = page.evaluate("window.sdfcsgEditor.state.version")
        page.get_by_label("primitive type").select_option("sphere")
        page.get_by_role("button", name="Add primitive", exact=True).click()
        page.wait_for_function("([t]) => window.sdfcsgEditor.measures.some(m => m.kind === 'add' && m.t > t)",
                               arg=[t], timeout=300_000)
        out.append(measures(page, "add", t)[0]["ms"])
        settle(page)
        page.get_by_role("button", name="Undo", exact=True).click()
        page.wait_for_function(f"window.sdfcsgEditor.state.version > {v + 1}")
        settle(page)
    return {"add_first_frame_ms": out[0], "add_later_median_ms": statistics.median(out[1:]) if len(out) > 1 else None}


def report(res: dict) -> None:
    print(f"\neditor benchmark ({res['machine']})")
    print(f"{'measure':28s} {'measured':>10s} {'target':>10s}  verdict")
    for k, target in TARGETS.items():
        v = res.get(k)
        if v is None:
            continue
        unit = "fps" if k in HIGHER_IS_BETTER else ("s" if k.endswith("_s") else "ms")
        if k in HIGHER_IS_BETTER:
            verdict = "met" if v >= target else f"missed: {target / v:.1f}x too slow ({target - v:.1f} fps short)"
        else:
            verdict = "met" if v <= target else f"missed by {v - target:.3g} {unit} ({v / target:.1f}x)"
        print(f"{k:28s} {v:10.3g} {target:10.3g}  {unit:4s} {verdict}")
        if verdict != "met":
            note = NOTES["edit_busy" if k.startswith("edit_busy") else k.split("_")[0]]
            res.setdefault("notes", {})[k] = note
            print(f"{'':28s} why: {note}")
    if res.get("add_later_median_ms") is not None:
        print(f"{'add_later_median_ms':28s} {res['add_later_median_ms']:10.3g}  (kernels of an add seen before)")


def markdown(res: dict) -> str:
    """The results as the markdown table of benchmarks/README.md (``--table`` prints it; the page's
    copy is written by ``benchmarks/tables.py``)."""
    from tables import editor

    return "\n".join(editor({"editor": res}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--json", default=None, help="results file (default: benchmarks/output/results.json)")
    where.add_argument("--write-results", action="store_true", help="write the tracked benchmarks/results.json")
    ap.add_argument("--quick", action="store_true", help="few repeats (a smoke run)")
    ap.add_argument("--table", action="store_true",
                    help="print the markdown table of the tracked results.json (measures nothing)")
    a = ap.parse_args(argv)
    if a.table:
        import json

        with open(results_path(tracked=True)) as f:
            print(markdown(json.load(f)["editor"]))
        return 0
    from playwright.sync_api import sync_playwright

    m = cpu_info()
    res = {"machine": f"{m['cpus']} cores, {simd_name(m)}, chromium headless (software compositing)",
           "resolution": "512x384", "targets": TARGETS}
    repeats = 6 if a.quick else 30
    seconds = 1.5 if a.quick else 4.0
    exe = chromium_path()
    if exe is None:
        raise SystemExit("bench_editor: Debian's chromium is not installed (apt-get install chromium)")
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            # Opening a scene: command start -> first frame drawn (the browser is already running);
            # cold: an empty kernel cache (a first run), then warm: the second run on that cache.
            cache = os.path.join(tmp, "drjit-cache")
            for which in ("open_cold_to_first_frame_s", "open_to_first_frame_s"):
                proc, url, t0 = start(os.path.join(ROOT, "examples", "holes.json"), cache=cache)
                try:
                    page = open_page(browser, url)
                    res[which] = time.perf_counter() - t0
                    page.close()
                finally:
                    stop_editor(proc)
            for n in (8, 64):
                path = os.path.join(tmp, f"n{n}.json")
                sc.save_scene(sc.Scene(make_body(n)), path)
                # A fresh kernel cache: the added primitive's kernel is a first compile, as for a user.
                proc, url, _ = start(path, cache=os.path.join(tmp, f"drjit-cache-{n}"))
                try:
                    page = open_page(browser, url)
                    if n == 8:
                        res.update(bench_edit(page, repeats, rest=True))
                        res.update(bench_edit(page, repeats, rest=False))
                        res.update(bench_add(page, 2 if a.quick else 4))
                    orb = bench_orbit(page, seconds)
                    res[f"orbit_fps_n{n}"] = orb["fps"]
                    res[f"orbit_input_hz_n{n}"] = orb["input_hz"]
                    page.close()
                finally:
                    stop_editor(proc)
        finally:
            browser.close()
    res = {k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in res.items()}
    report(res)
    path = write_results({"editor": res}, results_path(a.json, a.write_results), keep_others=True,
                         own=frozenset(("editor",)))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
