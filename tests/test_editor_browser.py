"""The editor end to end: ``sdfcsg edit`` in a subprocess, the page in Debian's chromium driven by
Playwright (sync API). Opens the page, waits for a frame, orbits, picks a primitive, edits a
parameter through its field (the viewport image changes), adds a primitive, undoes, saves and
exports a watertight mesh.

``SDFCSG_UPDATE_SCREENSHOT=1`` also writes the editor's picture for the README to
examples/images/editor.png and an animated edit (radius changed, a sphere added) to
examples/images/editor_edit.gif."""

import io
import json
import os
import shutil

import numpy as np
import pytest
from editor_browser import CHROMIUM_ARGS, ROOT, chromium_path, editor_output, start_editor, stop_editor

pytestmark = [pytest.mark.browser, pytest.mark.slow]


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    exe = chromium_path()
    if exe is None:
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def scene_file(tmp_path):
    p = tmp_path / "holes.json"
    shutil.copy(os.path.join(ROOT, "examples", "holes.json"), p)
    return p


@pytest.fixture
def editor_page(browser, scene_file):
    proc, url = start_editor(scene_file)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = ctx.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(url)
        yield page, url
    finally:
        ctx.close()
        stop_editor(proc)
        print("editor output:\n" + editor_output(proc))  # (pytest shows it for a failed test)
    assert errors == [], errors


def viewport_image(page) -> np.ndarray:
    from PIL import Image

    png = page.get_by_role("img", name="viewport").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32)


def state(page) -> dict:
    return page.evaluate("window.sdfcsgEditor.state")


def wait_frame_of_version(page, version, timeout=120_000):
    page.wait_for_function(f"window.sdfcsgEditor.lastFrame && window.sdfcsgEditor.lastFrame.version >= {version}",
                           timeout=timeout)


def wait_frames_after(page, n, timeout=60_000):
    page.wait_for_function(f"window.sdfcsgEditor.frames > {n}", timeout=timeout)


def drag(page, x0, y0, dx, dy, steps=12, button="left"):
    page.mouse.move(x0, y0)
    page.mouse.down(button=button)
    for i in range(1, steps + 1):
        page.mouse.move(x0 + dx * i / steps, y0 + dy * i / steps)
        page.wait_for_timeout(15)
    page.mouse.up(button=button)


def tree_names(page) -> list[str]:
    return page.get_by_role("treeitem").evaluate_all("els => els.map(e => e.getAttribute('aria-label'))")


def write_gif(pngs: list[bytes], path: str) -> None:
    from PIL import Image

    frames = [Image.open(io.BytesIO(b)).convert("RGB").quantize(128) for b in pngs]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=900, loop=0)


def test_editor_end_to_end(editor_page, scene_file, tmp_path):
    page, url = editor_page
    page.wait_for_function("window.sdfcsgEditor.frames > 0 && window.sdfcsgEditor.state", timeout=120_000)
    vp = page.get_by_role("img", name="viewport")
    box = vp.bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    assert state(page)["file"] == "holes.json"
    # Let refinement settle so that "changed" below means the view, not more samples.
    page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
    img0 = viewport_image(page)
    update = bool(os.environ.get("SDFCSG_UPDATE_SCREENSHOT"))
    gif = [vp.screenshot()] if update else []

    # Orbit: the view turns (new frames), then back to where it was.
    n = page.evaluate("window.sdfcsgEditor.frames")
    drag(page, cx, cy, 120, 0)
    wait_frames_after(page, n)
    page.wait_for_timeout(300)
    img_orbit = viewport_image(page)
    assert np.abs(img_orbit - img0).mean() > 2.0
    drag(page, cx, cy, -120, 0)
    page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)

    # Pick: the ball is in the middle of the initial view.
    page.mouse.click(cx, cy)
    page.wait_for_function("window.sdfcsgEditor.state.selection !== null", timeout=60_000)
    selected = page.locator("li[role=treeitem][aria-selected=true]")
    assert selected.get_attribute("aria-label") == "ball"
    radius = page.get_by_label("ball.radius", exact=True)
    assert float(radius.input_value()) == pytest.approx(1.0)
    # Vector parameters are three fields named by component.
    assert float(page.get_by_label("ball.center.x", exact=True).input_value()) == 0.0

    # A refused value: the project's message beside the field, nothing changed.
    v0 = state(page)["version"]
    radius.fill("-1")
    radius.press("Enter")
    alert = page.locator('[data-err-for="ball.radius"]')
    alert.wait_for(state="visible")
    page.wait_for_function("document.querySelector('[data-err-for=\"ball.radius\"]').textContent.length > 0")
    assert "must be > 0" in alert.text_content()
    assert state(page)["version"] == v0

    # An edit through the field: a new frame that shows it.
    page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
    before = viewport_image(page)
    radius.fill("0.75")
    radius.press("Enter")
    page.wait_for_function("window.sdfcsgEditor.state.version > %d" % v0, timeout=60_000)
    v1 = state(page)["version"]
    wait_frame_of_version(page, v1)
    page.wait_for_timeout(300)
    after = viewport_image(page)
    assert np.abs(after - before).mean() > 1.0
    assert alert.text_content() == ""
    if update:
        page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
        gif.append(vp.screenshot())

    # Add a primitive: a new tree item, a new frame (a new kernel), then undo.
    names0 = tree_names(page)
    page.get_by_label("primitive type").select_option("sphere")
    page.get_by_role("button", name="Add primitive", exact=True).click()
    page.wait_for_function(f"window.sdfcsgEditor.state.version > {v1}", timeout=60_000)
    v2 = state(page)["version"]
    names1 = tree_names(page)
    added = [x for x in names1 if x not in names0]
    assert [x for x in added if x.startswith("sphere")] != []  # (the root may be wrapped in a new union)
    wait_frame_of_version(page, v2)
    if update:
        page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
        gif.append(vp.screenshot())
        write_gif(gif, os.path.join(ROOT, "examples", "images", "editor_edit.gif"))
    page.get_by_role("button", name="Undo", exact=True).click()
    page.wait_for_function(f"window.sdfcsgEditor.state.version > {v2}", timeout=60_000)
    assert tree_names(page) == names0
    assert state(page)["can_redo"]

    # Save: the file holds the edit.
    page.get_by_role("button", name="Save", exact=True).click()
    page.wait_for_function("window.sdfcsgEditor.state.dirty === false", timeout=60_000)
    doc = json.loads(scene_file.read_text())
    ball = doc["body"]["children"][0]["children"][0]["children"][0]["children"][0]
    assert ball["name"] == "ball" and ball["radius"] == pytest.approx(0.75)

    if update:
        page.get_by_role("treeitem", name="ball", exact=True).locator(".item").first.click()
        page.wait_for_function("window.sdfcsgEditor.state.selection !== null")
        page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
        page.screenshot(path=os.path.join(ROOT, "examples", "images", "editor.png"))

    # Export mesh: a download of a watertight STL.
    trimesh = pytest.importorskip("trimesh")
    page.get_by_label("mesh format").select_option("stl")
    page.get_by_label("edge length").fill("0.05")
    with page.expect_download(timeout=120_000) as dl:
        page.get_by_role("button", name="Export mesh", exact=True).click()
    path = tmp_path / "out.stl"
    dl.value.save_as(path)
    mesh = trimesh.load(path, force="mesh")
    assert len(mesh.faces) > 100 and mesh.is_watertight


def test_keyboard_undo_and_names_of_the_contract(editor_page):
    page, _ = editor_page
    page.wait_for_function("window.sdfcsgEditor.frames > 0 && window.sdfcsgEditor.state", timeout=120_000)
    for name in ("Save", "Undo", "Redo", "Export mesh", "Screenshot", "Add primitive", "Compare with exact mesh",
                 "Fit", "Stop"):
        assert page.get_by_role("button", name=name, exact=True).count() == 1, name
    assert page.get_by_role("button", name="Save as…", exact=True).count() == 1
    for name in ("ball", "cube"):
        assert page.get_by_role("treeitem", name=name, exact=True).count() == 1, name
    assert page.get_by_role("treeitem", name="hole", exact=True).count() == 3  # a shared node, three uses
    assert page.get_by_role("img", name="viewport", exact=True).count() == 1
    page.get_by_role("treeitem", name="cube", exact=True).locator(".item").first.click()
    page.wait_for_function("window.sdfcsgEditor.state.selection !== null")
    for comp in "xyz":
        assert page.get_by_label(f"cube.size.{comp}", exact=True).count() == 1
    field = page.get_by_label("cube.size.x", exact=True)
    field.fill("1.2")
    field.press("Enter")
    page.wait_for_function("window.sdfcsgEditor.state.version === 1")
    page.get_by_role("img", name="viewport").focus()
    page.keyboard.press("Control+z")
    page.wait_for_function("window.sdfcsgEditor.state.version === 2 && !window.sdfcsgEditor.state.can_undo")
    assert float(field.input_value()) == pytest.approx(1.6)
    page.keyboard.press("Control+Shift+z")
    page.wait_for_function("window.sdfcsgEditor.state.version === 3")
    assert float(field.input_value()) == pytest.approx(1.2)


def test_tree_operations_and_gizmo_drag(editor_page):
    page, _ = editor_page
    page.wait_for_function("window.sdfcsgEditor.frames > 0 && window.sdfcsgEditor.state", timeout=120_000)

    def version():
        return state(page)["version"]

    def click_item(name):
        page.get_by_role("treeitem", name=name, exact=True).first.locator(".item").first.click()
        page.wait_for_function(f"document.querySelector('li[role=treeitem][aria-selected=true]')"
                               f"?.getAttribute('aria-label') === {json.dumps(name)}")

    def after(v):
        page.wait_for_function(f"window.sdfcsgEditor.state.version > {v}", timeout=60_000)

    click_item("ball")
    v = version()
    page.get_by_label("wrap type").select_option("union")
    page.get_by_role("button", name="Wrap", exact=True).click()
    after(v)
    v = version()
    page.get_by_label("new name").fill("blob")
    page.get_by_role("button", name="Rename", exact=True).click()
    after(v)
    assert page.get_by_role("treeitem", name="blob", exact=True).count() == 1
    # A bad name: the model's message, nothing changed.
    v = version()
    page.get_by_label("new name").fill("cube")
    page.get_by_role("button", name="Rename", exact=True).click()
    page.wait_for_function("document.getElementById('tree-err').textContent.length > 0")
    assert version() == v

    # Move the cube into the new union by drag and drop; undo restores the tree.
    names0 = tree_names(page)
    page.get_by_role("treeitem", name="cube", exact=True).drag_to(
        page.get_by_role("treeitem", name="blob", exact=True).locator(".item").first)
    after(v)
    blob = page.get_by_role("treeitem", name="blob", exact=True)
    assert blob.get_by_role("treeitem", name="cube", exact=True).count() == 1
    v = version()
    page.get_by_role("button", name="Undo", exact=True).click()
    after(v)
    assert tree_names(page) == names0

    # The same move by cut and paste (keyboard), and its undo.
    click_item("cube")
    page.get_by_role("img", name="viewport").focus()
    page.keyboard.press("Control+x")
    click_item("blob")
    v = version()
    page.get_by_role("img", name="viewport").focus()
    page.keyboard.press("Control+v")
    after(v)
    assert blob.get_by_role("treeitem", name="cube", exact=True).count() == 1
    v = version()
    page.keyboard.press("Control+z")
    after(v)
    assert tree_names(page) == names0

    # Lights: a refused value beside its field.
    v = version()
    env = page.get_by_label("lights.env", exact=True)
    env.fill("-1")
    env.press("Enter")
    page.wait_for_function("document.querySelector('[data-err-for=\"lights.env\"]').textContent.length > 0")
    assert "must be >= 0" in page.locator('[data-err-for="lights.env"]').text_content() and version() == v
    env.fill("0.5")
    env.press("Enter")
    after(v)
    assert state(page)["lights"]["env"] == pytest.approx(0.5)

    click_item("ball")
    v = version()
    page.get_by_role("button", name="Duplicate", exact=True).click()
    after(v)
    assert len(tree_names(page)) > len(names0)
    v = version()
    page.get_by_role("button", name="Delete", exact=True).click()
    after(v)

    # Gizmo: dragging the x handle moves the selection along x, one undo step for the drag.
    click_item("cube")
    page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
    v = version()
    handle = page.locator("#gizmo circle[data-axis=x]").bounding_box()
    drag(page, handle["x"] + handle["width"] / 2, handle["y"] + handle["height"] / 2, -40, 20)
    after(v)
    page.wait_for_timeout(300)
    center = next(p for p in state(page)["params"] if p["key"] == "cube.center")["value"]
    assert center[0] != 0.0 and center[1] == 0.0 and center[2] == 0.0
    v = version()
    page.get_by_role("button", name="Undo", exact=True).click()
    after(v)
    assert next(p for p in state(page)["params"] if p["key"] == "cube.center")["value"] == [0.0, 0.0, 0.0]


def test_screenshot_compare_fit_and_recovery(browser, scene_file, tmp_path):
    from PIL import Image

    proc, url = start_editor(scene_file)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = ctx.new_page()
    try:
        page.goto(url)
        page.wait_for_function("window.sdfcsgEditor.frames > 0 && window.sdfcsgEditor.state", timeout=120_000)
        page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=120_000)
        # Screenshot: a PNG download of the view, used as the fit's target below.
        with page.expect_download(timeout=60_000) as dl:
            page.get_by_role("button", name="Screenshot", exact=True).click()
        target = tmp_path / "target.png"
        dl.value.save_as(target)
        assert Image.open(target).size == (512, 384)

        page.get_by_role("button", name="Compare with exact mesh", exact=True).click()
        page.locator("#compare-out img").wait_for(timeout=300_000)
        assert "sign_agreement" in page.locator("#compare-out").inner_text()

        # Fit the ball's radius back to the target after an edit: a live loss curve, then Stop
        # keeps the best values as one undoable edit.
        page.get_by_role("treeitem", name="ball", exact=True).locator(".item").first.click()
        page.wait_for_function("window.sdfcsgEditor.state.selection !== null")
        radius = page.get_by_label("ball.radius", exact=True)
        radius.fill("0.9")
        radius.press("Enter")
        page.wait_for_function("window.sdfcsgEditor.state.version === 1")
        page.get_by_label("target images").set_input_files(str(target))
        page.locator("#fit-targets li").wait_for()
        page.get_by_label("fit ball.radius", exact=True).check()
        page.get_by_label("iterations").fill("200")
        page.get_by_role("button", name="Fit", exact=True).click()
        page.wait_for_function("window.sdfcsgEditor.fit.length >= 3", timeout=300_000)
        losses = page.evaluate("window.sdfcsgEditor.fit.map(p => p[1])")
        assert all(x >= 0 for x in losses)
        page.get_by_role("button", name="Stop", exact=True).click()
        page.wait_for_function("window.sdfcsgEditor.results.some(r => r.op === 'fit')", timeout=300_000)
        page.wait_for_function("window.sdfcsgEditor.state.version === 2")
        fitted = float(radius.input_value())
        assert fitted != pytest.approx(0.9, abs=1e-6)
        page.get_by_role("button", name="Undo", exact=True).click()
        page.wait_for_function("window.sdfcsgEditor.state.version === 3")
        assert float(radius.input_value()) == pytest.approx(0.9)
        # Unsaved work goes to the sidecar (autosave every few seconds).
        sidecar = scene_file.parent / ".holes.json.autosave.json"
        page.wait_for_timeout(4000)
        assert sidecar.exists()
    finally:
        ctx.close()
        stop_editor(proc)
    # Reopening offers the autosaved work; Restore brings it back as one undoable edit.
    proc, url = start_editor(scene_file)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    try:
        page.goto(url)
        page.wait_for_function("window.sdfcsgEditor.state", timeout=120_000)
        page.get_by_role("button", name="Restore", exact=True).wait_for()
        page.get_by_role("button", name="Restore", exact=True).click()
        page.wait_for_function("window.sdfcsgEditor.state.version === 1 && window.sdfcsgEditor.state.dirty")
        page.get_by_role("treeitem", name="ball", exact=True).locator(".item").first.click()
        page.wait_for_function("window.sdfcsgEditor.state.selection !== null")
        assert float(page.get_by_label("ball.radius", exact=True).input_value()) == pytest.approx(0.9)
        assert page.locator("#recovery").is_hidden()
    finally:
        ctx.close()
        stop_editor(proc)


def test_the_page_takes_input_and_shows_a_busy_mark_while_a_kernel_compiles(browser, tmp_path):
    import sdfcsg as sc

    rng = np.random.default_rng(7)
    body = sc.union(*[sc.sphere(0.18, center=tuple(float(x) for x in rng.uniform(-1, 1, 3))) for _ in range(48)])
    scene = tmp_path / "many.json"
    sc.save_scene(sc.Scene(body), scene)
    # An empty kernel cache: the added primitive's kernel is a real compile.
    proc, url = start_editor(scene, env={"DRJIT_CACHE_DIR": str(tmp_path / "kernels")})
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        page.goto(url)
        page.wait_for_function("window.sdfcsgEditor.frames > 0 && window.sdfcsgEditor.state", timeout=300_000)
        page.wait_for_function("window.sdfcsgEditor.lastFrame.final", timeout=300_000)
        page.evaluate("""() => {
            window.__busy = [];
            const el = document.getElementById("busy");
            new MutationObserver(() => window.__busy.push([!el.hidden, window.sdfcsgEditor.sent]))
                .observe(el, {attributes: true});
            // A drag that goes on through the compile: pointer events every animation frame.
            const c = document.getElementById("viewport"), r = c.getBoundingClientRect();
            const ev = (type, x) => c.dispatchEvent(new PointerEvent(type, {clientX: x, clientY: r.top + 100,
                button: 0, buttons: 1, pointerId: 3, bubbles: true}));
            ev("pointerdown", r.left + 100);
            let i = 0;
            window.__dragging = true;
            const step = () => { if (!window.__dragging) return; ev("pointermove", r.left + 100 + (i++ % 200));
                                 requestAnimationFrame(step); };
            requestAnimationFrame(step);
        }""")
        v = state(page)["version"]
        page.get_by_role("button", name="Add primitive", exact=True).click()
        page.wait_for_function(f"window.sdfcsgEditor.lastFrame.version > {v}", timeout=300_000)
        page.wait_for_function("window.__busy.length >= 2 && !window.__busy[window.__busy.length - 1][0]",
                               timeout=60_000)
        page.evaluate("window.__dragging = false")
        marks = page.evaluate("window.__busy")
        shown = next(m for m in marks if m[0])
        hidden = next(m for m in marks[marks.index(shown):] if not m[0])
        assert hidden[1] > shown[1]  # messages went out while the kernel compiled
        assert page.locator("#busy").is_hidden()
    finally:
        page.close()
        stop_editor(proc)
