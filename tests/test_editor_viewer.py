"""The editor's Viewer (sdfcsg.editor.viewer): frames from its worker thread, picking, jobs."""

import copy
import io
import json
import math
import threading
import time
import zipfile

import numpy as np
import pytest
from PIL import Image

import sdfcsg as sc
from sdfcsg.editor.viewer import EXPORT_FORMATS, Viewer, ViewerClosed

RES = (64, 48)
TOP = {"origin": [0.0, 0.0, 6.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 40.0}


def holes_doc():
    return sc.scene_to_dict(sc.load_scene("examples/holes.json"))


def _values(doc):
    def plain(v):
        a = np.asarray(v, dtype=np.float64).ravel()
        return float(a[0]) if a.size == 1 else a.tolist()
    return {k: plain(v) for k, v in sc.scene_from_dict(doc).body.params().items()}


def values_of(doc, viewer):
    """The document's parameter values by key (built on the viewer's worker, which owns Dr.Jit)."""
    return viewer.job(_values, doc).result(timeout=60)


class Sink:
    """on_frame for the tests: keeps the frames, acks them unless told not to."""

    def __init__(self, ack=True):
        self.frames = []
        self.cond = threading.Condition()
        self.auto_ack = ack
        self.viewer = None

    def __call__(self, frame):
        with self.cond:
            self.frames.append(frame)
            self.cond.notify_all()
        if self.auto_ack:
            self.viewer.ack(frame.id)

    def wait(self, pred=lambda f: True, start=0, timeout=120.0):
        """The first frame from index ``start`` on for which ``pred`` holds."""
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                for f in self.frames[start:]:
                    if pred(f):
                        return f
                left = end - time.monotonic()
                if left <= 0:
                    got = [(f.version, f.spp) for f in self.frames]
                    raise AssertionError(f"no such frame in {timeout} s; got {got}")
                self.cond.wait(left)

    def count(self):
        with self.cond:
            return len(self.frames)


def fresh(v, doc, values=None) -> np.ndarray:
    """A fresh 1-spp render of ``doc`` (with ``values``) at the viewer's camera, 8-bit sRGB, as
    the viewer's full frames are (rendered on its worker)."""
    from sdfcsg.render import srgb_encode

    def render():
        scene = sc.scene_from_dict(doc)
        if values:
            scene.body.set_params(values)
        img = sc.render(scene, camera=sc.Camera(**v.camera), resolution=RES, spp=1, seed=0)
        return np.round(srgb_encode(img) * 255.0)
    return v.job(render).result(timeout=120)


def decode(frame) -> np.ndarray:
    img = Image.open(io.BytesIO(frame.jpeg))
    assert img.format == "JPEG"
    return np.asarray(img.convert("RGB"), dtype=np.float64)


@pytest.fixture
def make_viewer():
    made = []

    def make(ack=True, **kw):
        sink = Sink(ack)
        kw.setdefault("resolution", RES)
        v = Viewer(sink, **kw)
        sink.viewer = v
        made.append(v)
        return v, sink
    yield make
    for v in made:
        v.close()


def started(make_viewer, doc=None, camera=None, **kw):
    """A viewer showing ``doc`` (holes.json) after its first frame."""
    v, sink = make_viewer(**kw)
    doc = holes_doc() if doc is None else doc
    if camera is not None:
        v.set_camera(camera)
    v.submit(doc, 1, 1, values_of(doc, v))
    first = sink.wait()
    return v, sink, doc, first


def test_frames_are_jpeg_of_the_frame_size(make_viewer):
    v, sink, doc, first = started(make_viewer, resolution=(128, 96))
    assert (first.width, first.height, first.spp, first.version) == (128, 96, 1, 1)
    assert first.compiled and first.error is None and first.aov is None
    assert Image.open(io.BytesIO(first.jpeg)).size == (128, 96)
    assert decode(first).std() > 5  # an image, not a blank
    n = sink.count()
    v.set_resolution(64, 48)
    f = sink.wait(lambda f: f.width == 64, start=n)
    assert f.compiled and Image.open(io.BytesIO(f.jpeg)).size == (64, 48)
    for bad in ((63, 48), (4096, 48), (0, 48), (64.0, 48), (True, 48)):
        with pytest.raises(ValueError):
            v.set_resolution(*bad)


def test_parameter_edit_takes_the_fast_path(make_viewer):
    v, sink, doc, first = started(make_viewer)
    values = values_of(doc, v)
    values["ball.radius"] = 0.85
    n = sink.count()
    v.submit(doc, 2, 1, values, inputs=5)
    f = sink.wait(lambda f: f.version == 2, start=n)
    assert f.spp == 1 and not f.compiled and f.inputs == 5
    assert np.abs(decode(f) - decode(first)).max() > 30
    # The same values once more: the image is the same (the fast path set them on the body).
    values["ball.radius"] = 1.0
    n = sink.count()
    v.submit(doc, 3, 1, values)
    g = sink.wait(lambda f: f.version == 3 and f.spp == 1, start=n)
    assert not g.compiled
    assert np.abs(decode(g) - decode(first)).mean() < 1.0


def test_structural_edit_reloads(make_viewer):
    statuses = []
    v, sink, doc, first = started(make_viewer, on_status=statuses.append)
    doc2 = copy.deepcopy(doc)
    doc2["body"] = {"type": "union", "children": [doc["body"], {"type": "sphere", "name": "sphere1", "radius": 0.5,
                                                               "center": [0.0, 0.0, 1.3]}]}
    n = sink.count()
    v.submit(doc2, 2, 2, values_of(doc2, v))
    f = sink.wait(lambda f: f.version == 2, start=n)
    assert f.compiled and f.spp == 1
    assert np.abs(decode(f) - decode(first)).max() > 30
    # The status went busy for the new kernels and back; jobs show by name.
    flags = [st["compiling"] for st in statuses]
    assert flags.count(True) >= 2 and not flags[-1]
    assert v.status["compiling"] is False
    assert any(st["job"] == "job" for st in statuses)  # (values_of ran as a job)


def test_latest_wins_with_one_frame_in_flight(make_viewer):
    v, sink, doc, first = started(make_viewer, ack=False)
    values = values_of(doc, v)
    for i in range(2, 21):
        values["ball.radius"] = 1.0 - 0.01 * i
        v.submit(doc, i, 1, dict(values))
    time.sleep(0.5)
    assert sink.count() == 1  # nothing until the ack
    v.ack(first.id)
    f = sink.wait(start=1)
    assert f.version == 20
    time.sleep(0.3)
    assert sink.count() == 2
    v.ack(f.id - 1)  # an old frame's ack does not release the new one
    time.sleep(0.3)
    assert sink.count() == 2
    v.ack(f.id)
    g = sink.wait(start=2)
    assert g.version == 20 and g.spp > 1  # refinement of the newest
    assert all(fr.version in (1, 20) for fr in sink.frames)


def test_camera_change_without_reload(make_viewer):
    v, sink, doc, first = started(make_viewer)
    assert v.camera == {"origin": [4.0, 3.0, 2.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 40.0}
    n = sink.count()
    v.set_camera({**v.camera, "origin": [3.0, 4.0, 2.5]}, interactive=True, inputs=7)
    f = sink.wait(lambda f: f.inputs == 7, start=n)
    assert not f.compiled and f.spp == 1
    assert np.abs(decode(f) - decode(first)).max() > 30
    assert v.camera["origin"] == [3.0, 4.0, 2.5]
    # Back to the first camera: the first image again.
    n = sink.count()
    v.set_camera({"origin": [4.0, 3.0, 2.0], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 40}, inputs=8)
    g = sink.wait(lambda f: f.inputs == 8, start=n)
    assert np.abs(decode(g) - decode(first)).mean() < 1.0
    with pytest.raises(ValueError, match="camera.fov"):
        v.set_camera({**v.camera, "fov": 500})
    with pytest.raises(ValueError, match="camera.zoom"):
        v.set_camera({**v.camera, "zoom": 2})
    with pytest.raises(ValueError, match="interactive"):
        v.set_camera(v.camera, interactive="yes")


def test_aovs(make_viewer):
    v, sink, doc, first = started(make_viewer)
    shaded = decode(first)
    for aov in ("normal", "depth", "ao"):
        n = sink.count()
        v.set_aov(aov)
        f = sink.wait(lambda f, aov=aov: f.aov == aov, start=n)
        assert f.compiled and (f.width, f.height) == RES
        assert np.abs(decode(f) - shaded).max() > 30
    n = sink.count()
    v.set_aov(None)
    f = sink.wait(lambda f: f.aov is None and f.spp == 1, start=n)
    assert not f.compiled  # (the shaded scene was kept)
    assert np.abs(decode(f) - shaded).mean() < 1.0
    for bad in ("bogus", 3, ["depth"]):
        with pytest.raises(ValueError, match="aov"):
            v.set_aov(bad)


def test_refinement_to_max_spp_and_restart_on_change(make_viewer):
    v, sink, doc, first = started(make_viewer, max_spp=12)
    final = sink.wait(lambda f: f.final)
    spps = [f.spp for f in sink.frames]
    assert spps == sorted(spps) and spps[0] == 1 and final.spp == 12
    assert v.status["spp"] == 12
    n = sink.count()
    time.sleep(0.3)
    assert sink.count() == n  # at rest after the last pass: no more frames
    values = values_of(doc, v)
    values["cube.size"] = [1.5, 1.5, 1.5]
    v.submit(doc, 2, 1, values)
    f = sink.wait(lambda f: f.version == 2, start=n)
    assert f.spp == 1 and not f.final
    assert sink.wait(lambda f: f.version == 2 and f.final, start=n).spp == 12
    # The incremental frame after the passes is a fresh render of the same state (up to the
    # JPEG's error, as the first frame's against its fresh render).
    jpeg_error = np.abs(fresh(v, doc, values_of(doc, v)) - decode(first)).mean()
    assert np.abs(fresh(v, doc, values) - decode(f)).mean() < jpeg_error + 1.0
    # Refined frames average new samples: less noise than the 1-spp frame of the same state.
    assert np.abs(decode(final) - decode(first)).max() > 0


def _project(cam, p, res=RES):
    """Image position in [0, 1]^2 of the world point ``p`` (Mitsuba's perspective, fov along x)."""
    o, t, up = (np.asarray(cam[k], dtype=np.float64) for k in ("origin", "target", "up"))
    d = (t - o) / np.linalg.norm(t - o)
    left = np.cross(up, d)
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    q = np.asarray(p, dtype=np.float64) - o
    z = q @ d
    tx = math.tan(math.radians(cam["fov"]) / 2)
    ty = tx * res[1] / res[0]
    return 0.5 - (q @ left) / z / (2 * tx), 0.5 - (q @ new_up) / z / (2 * ty)


def test_pick_holes_occurrences(make_viewer):
    v, sink, doc, first = started(make_viewer, camera=TOP)
    # From above: the ball's cap, the cube's top face, the z hole's opening (a miss: the
    # holes meet there and the ray leaves through the bottom) and beside the body.
    cases = [((0.75, 0.0, 0.66), [0, 0, 0, 0]), ((0.5, 0.2, 0.8), [0, 0, 0, 1]),
             ((0.0, 0.0, 0.8), None), ((1.5, 1.0, 0.0), None)]
    for p, want in cases:
        assert v.pick(*_project(TOP, p)).result(timeout=60) == want, p
    # The three occurrences of the shared hole, each at its own path (walls seen obliquely).
    side = {"origin": [3.0, 0.0, 3.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 40.0}
    v.set_camera(side)
    assert v.pick(*_project(side, (-0.4, 0.0, 0.5))).result(timeout=60) == [0, 0, 1]  # the z hole
    front = {"origin": [4.0, 0.0, 1.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 40.0}
    v.set_camera(front)
    assert v.pick(*_project(front, (0.6, 0.0, -0.4))).result(timeout=60) == [1, 0]  # the x hole
    along_y = {"origin": [0.0, 4.0, 1.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 40.0}
    v.set_camera(along_y)
    assert v.pick(*_project(along_y, (0.0, 0.6, -0.4))).result(timeout=60) == [0, 1, 0]  # the y hole
    for bad in ((1.5, 0.5), (0.5, -0.1), (math.nan, 0.5), ("0.5", 0.5), (True, 0.5)):
        with pytest.raises(ValueError):
            v.pick(*bad)


def test_pick_smooth_union(make_viewer):
    body = sc.box((3.0, 3.0, 0.2), center=(0.0, 0.0, -0.6), name="floor") | sc.union(
        sc.sphere(0.5, center=(-0.4, 0.0, 0.0), name="a"), sc.sphere(0.5, center=(0.4, 0.0, 0.0), name="b"),
        k=0.3, name="blob").translate((0.0, 0.2, 0.0), name="move")
    doc = sc.scene_to_dict(sc.Scene(body=body, camera=sc.Camera(**TOP)))
    v, sink, doc, first = started(make_viewer, doc=doc)
    assert v.pick(*_project(TOP, (-0.6, 0.2, 0.3))).result(timeout=60) == [1, 0, 0]
    assert v.pick(*_project(TOP, (0.6, 0.2, 0.3))).result(timeout=60) == [1, 0, 1]
    assert v.pick(*_project(TOP, (1.2, -1.2, -0.5))).result(timeout=60) == [0]
    assert v.pick(*_project(TOP, (2.0, 0.5, -0.5))).result(timeout=60) is None


def _mesh(data: bytes, fmt: str):
    import trimesh

    if fmt == "3mf":  # (trimesh's 3MF reader needs lxml; the package is plain XML)
        import xml.etree.ElementTree as ET

        with zipfile.ZipFile(io.BytesIO(data)) as z:
            root = ET.fromstring(z.read("3D/3dmodel.model"))
        ns = "{http://schemas.microsoft.com/3dmanufacturing/core/2015/02}"
        verts = [[float(e.get(c)) for c in "xyz"] for e in root.iter(ns + "vertex")]
        tris = [[int(e.get(c)) for c in ("v1", "v2", "v3")] for e in root.iter(ns + "triangle")]
        return trimesh.Trimesh(verts, tris)
    m = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh")
    m.merge_vertices()
    return m


def test_export_watertight_in_each_format(make_viewer):
    v, sink, doc, first = started(make_viewer)
    for fmt in EXPORT_FORMATS:
        data = v.export(fmt, 0.08).result(timeout=120)
        mesh = _mesh(data, fmt)
        assert len(mesh.faces) > 100 and mesh.is_watertight, fmt
        assert 0.5 < mesh.volume < 1.6 ** 3, fmt
    for bad in (("exe", 0.1), (".stl", 0.1), (3, 0.1), ("stl", -1), ("stl", 0), ("stl", math.inf), ("stl", "0.1")):
        with pytest.raises(ValueError):
            v.export(*bad)
    with pytest.raises(ValueError, match="^export stl: body 'difference' is empty"):
        v.export("stl", 1e4).result(timeout=60)
    with pytest.raises(ValueError, match="max_samples"):
        v.export("stl", 1e-6).result(timeout=60)
    # A grid the library would mesh (5e8 samples, minutes and gigabytes) is refused for the page.
    with pytest.raises(ValueError, match="max_samples"):
        v.export("stl", 0.002).result(timeout=60)


def test_export_follows_the_latest_document(make_viewer):
    doc = sc.scene_to_dict(sc.sphere(0.5, name="ball"))
    v, sink, doc, first = started(make_viewer, doc=doc)
    small = _mesh(v.export("stl", 0.05).result(timeout=120), "stl").volume
    v.submit(doc, 2, 1, {"ball.radius": 0.8, "ball.center": [0.0, 0.0, 0.0], "ball.albedo": [0.8, 0.8, 0.8]})
    big = _mesh(v.export("stl", 0.05).result(timeout=120), "stl").volume
    assert big / small == pytest.approx(0.8 ** 3 / 0.5 ** 3, rel=0.05)


def test_compare_figures_and_sheet(make_viewer):
    v, sink, doc, first = started(make_viewer)
    out = v.compare().result(timeout=300)
    assert out["reference"] == "exact"
    assert out["sign_agreement"] > 0.99 and out["volume_rel_err"] < 0.05
    assert out["sheet_png"][:8] == b"\x89PNG\r\n\x1a\n"
    json.dumps({k: val for k, val in out.items() if k != "sheet_png"}, allow_nan=False)  # JSON-ready


def test_compare_grid_follows_the_body_scale(make_viewer):
    # At 0.02 a radius-40 ball would be a 4,000^3 grid; the page's compare samples it as the unit one.
    doc = sc.scene_to_dict(sc.Scene(body=sc.sphere(40.0, name="ball"),
                                    camera=sc.Camera(origin=(160, 120, 80), target=(0, 0, 0))))
    v, sink, doc, first = started(make_viewer, doc=doc)
    out = v.compare().result(timeout=300)
    assert out["edge_length"] == pytest.approx(0.8) and out["volume_rel_err"] < 0.05


def test_screenshot_png(make_viewer):
    v, sink, doc, first = started(make_viewer)
    png = v.screenshot().result(timeout=60)
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG" and img.size == RES
    assert np.abs(np.asarray(img.convert("RGB"), dtype=np.float64) - decode(first)).mean() < 10


def _fit_setup(make_viewer):
    cam = {"origin": [0.0, -3.0, 1.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 40.0}
    body = sc.sphere(0.6, center=(0.0, 0.0, 0.0), name="ball")
    doc = sc.scene_to_dict(sc.Scene(body=body, camera=sc.Camera(**cam)))
    v, sink, doc, first = started(make_viewer, doc=doc)
    sink.before = sink.wait(lambda f: f.final)
    truth = sc.Scene(body=sc.sphere(0.75, name="ball"), camera=sc.Camera(**cam))
    # The target from the known value, on the worker (all Dr.Jit work is the viewer's).
    target = v.job(sc.render, truth, None, RES, 4).result(timeout=120)
    return v, sink, cam, target


def test_fit_moves_toward_the_target(make_viewer):
    v, sink, cam, target = _fit_setup(make_viewer)
    seen = []
    n = sink.count()
    res = v.fit([(None, target)], ["ball.radius"], iterations=40, lr=0.02,
                on_progress=lambda it, loss, values: seen.append((it, loss, values))).result(timeout=600)
    r = res["values"]["ball.radius"]
    assert abs(r - 0.75) < 0.5 * abs(0.6 - 0.75), res
    assert len(res["loss"]) == len(seen) and min(res["loss"]) < res["loss"][0]
    assert not res["stopped"]
    assert sink.count() > n  # frames during the fit
    # After the fit the viewer shows the document again (radius 0.6), refined as before it.
    f = sink.wait(lambda f: f.final, start=n)
    assert np.abs(decode(f) - decode(sink.before)).mean() < 1.0


def test_stop_fit_keeps_the_best_values(make_viewer):
    v, sink, cam, target = _fit_setup(make_viewer)
    seen = []

    def progress(it, loss, values):
        seen.append(values)
        if it == 3:
            v.stop_fit()
    res = v.fit([(cam, target)], ["ball.radius"], iterations=200, lr=0.02, on_progress=progress).result(timeout=600)
    assert res["stopped"] and len(res["loss"]) == 4
    best = int(np.argmin(res["loss"]))
    want = {"ball.radius": 0.6} if best == 0 else seen[best - 1]
    assert res["values"]["ball.radius"] == pytest.approx(want["ball.radius"])
    with pytest.raises(ValueError):
        v.fit([(cam, np.zeros((2, 2, 3)))], ["ball.radius"])
    with pytest.raises(ValueError):
        v.fit([], ["ball.radius"])
    with pytest.raises(KeyError):
        v.fit([(cam, target)], ["nope.radius"]).result(timeout=60)


def test_bad_documents_do_not_stop_the_worker(make_viewer):
    v, sink, doc, first = started(make_viewer)
    bad = copy.deepcopy(doc)
    bad["body"]["children"][1]["child"]["radius"] = -1.0  # a shared copy that differs
    n = sink.count()
    v.submit(bad, 2, 2, {})
    f = sink.wait(lambda f: f.error is not None, start=n)
    assert "hole" in f.error and f.version == 1
    assert v.status["error"]["version"] == 2
    n = sink.count()
    v.submit({"format": "nope"}, 3, 3, {})
    f = sink.wait(lambda f: f.error is not None, start=n)
    assert "format" in f.error
    n = sink.count()
    v.submit(doc, 4, 1, {"ball.radius": -2.0})  # a value the body refuses
    f = sink.wait(lambda f: f.error is not None, start=n)
    assert "ball.radius" in f.error
    with pytest.raises(TypeError):
        v.submit("body", 5, 1, {})
    with pytest.raises(ValueError):
        v.submit(doc, -1, 1, {})
    # A failing job, then a good document: rendered as usual.
    with pytest.raises(ZeroDivisionError):
        v.job(lambda: 1 / 0).result(timeout=60)
    values = values_of(doc, v)
    values["ball.radius"] = 0.9
    n = sink.count()
    v.submit(doc, 6, 1, values)
    f = sink.wait(lambda f: f.version == 6, start=n)
    assert f.error is None and v.status["error"] is None


def test_a_failing_on_frame_does_not_stop_the_worker(make_viewer):
    calls = []

    def on_frame(f):
        calls.append(f)
        if len(calls) == 1:
            raise RuntimeError("socket closed")
        v.ack(f.id)
    v = Viewer(on_frame, resolution=RES, max_spp=8)
    try:
        v.submit(holes_doc(), 1, 1, {})
        end = time.monotonic() + 120
        while not any(f.final for f in calls) and time.monotonic() < end:
            time.sleep(0.05)
        assert any(f.final for f in calls)
        assert "socket closed" in v.status["error"]["message"]
    finally:
        v.close()


def test_close_joins_the_worker():
    v = Viewer(lambda f: v.ack(f.id), resolution=RES)
    v.submit(holes_doc(), 1, 1, {})
    time.sleep(0.2)
    v.close()
    assert not any(t.name == "sdfcsg-viewer" and t.is_alive() for t in threading.enumerate())
    with pytest.raises(ViewerClosed):
        v.pick(0.5, 0.5).result(timeout=5)


def test_light_edits_without_reload(make_viewer):
    sky = {"type": "constant", "radiance": 0.25}
    sun = {"type": "directional", "direction": [-0.4, -0.3, -0.8], "irradiance": 3.0}
    doc = holes_doc()
    doc["lights"] = [sky, sun]
    v, sink, doc, first = started(make_viewer, doc=doc)
    values = values_of(doc, v)
    doc2 = copy.deepcopy(doc)
    doc2["lights"] = [{**sky, "radiance": 0.5}, {**sun, "direction": [0.5, 0.2, -0.8], "irradiance": 2.0}]
    n = sink.count()
    v.submit(doc2, 2, 1, values)
    f = sink.wait(lambda f: f.version == 2, start=n)
    assert not f.compiled and f.spp == 1
    assert np.abs(decode(f) - decode(first)).max() > 30
    # The image of a fresh render with those lights (up to the JPEG's error, as the first
    # frame's against its fresh render).
    jpeg_error = np.abs(fresh(v, doc) - decode(first)).mean()
    assert np.abs(fresh(v, doc2) - decode(f)).mean() < jpeg_error + 1.0
    # Another number of lights: a new scene.
    doc3 = copy.deepcopy(doc2)
    doc3["lights"] = doc2["lights"][:1]
    n = sink.count()
    v.submit(doc3, 3, 1, values)
    assert sink.wait(lambda f: f.version == 3, start=n).compiled
    # A bad light: refused, named.
    doc4 = copy.deepcopy(doc2)
    doc4["lights"][0]["radiance"] = -1.0
    n = sink.count()
    v.submit(doc4, 4, 1, values)
    assert "lights[0]" in sink.wait(lambda f: f.error is not None, start=n).error


def test_documents_of_the_editor_model(make_viewer):
    from sdfcsg.editor.model import EditorModel

    m = EditorModel("examples/holes.json")
    v, sink = make_viewer()

    def show(inputs):
        n = sink.count()
        v.submit(m.document(), m.version, m.structure, m.values(), inputs=inputs)
        return sink.wait(lambda f: f.inputs == inputs, start=n)

    first = show(1)
    assert first.compiled
    m.apply({"op": "set", "key": "ball.radius", "value": 0.9})
    edited = show(2)
    assert not edited.compiled and np.abs(decode(edited) - decode(first)).max() > 30
    m.apply({"op": "add", "type": "sphere", "parent": None})
    assert show(3).compiled
    m.undo()
    undone = show(4)  # (the scene loaded before the add, kept: no new load)
    assert not undone.compiled and np.abs(decode(undone) - decode(edited)).mean() < 1.0
    m.redo()
    assert not show(5).compiled
    m.undo()
    show(6)
    m.apply({"op": "lights", "env": 0.5})
    show(7)
    m.apply({"op": "lights", "env": 0.1})
    assert not show(8).compiled
    # A picked path is one the model selects: the ball at the image centre.
    path = v.pick(0.5, 0.5).result(timeout=60)
    m.apply({"op": "select", "path": path})
    node = m.state()["tree"]
    for i in path:
        node = node["children"][i]
    assert node["label"] == "ball"


@pytest.mark.slow  # (about 20 s: the kernels of a 1,000-deep tree)
def test_deep_trees(make_viewer):
    d = {"type": "sphere", "name": "ball", "radius": 0.5}
    for _ in range(1000):  # (deeper than Python's default recursion limit allows the walks)
        d = {"type": "translate", "offset": [0.0, 0.0, 0.0001], "child": d}
    doc = {"format": "sdfcsg-scene", "version": 1, "body": d}
    v, sink, doc, first = started(make_viewer, doc=doc)
    assert first.error is None and decode(first).std() > 5
    assert v.pick(0.5, 0.5).result(timeout=120) == [0] * 1000
