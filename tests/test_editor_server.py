"""The editor's server protocol (sdfcsg.editor.server) with Starlette's TestClient: edits, undo and
redo, structural edits, refused values, saving, the token / Origin / Host checks, two tabs, frames,
uploads and downloads, and malformed messages. The viewer is a small stand-in (no Dr.Jit): these
tests are about the server and the real EditorModel behind it."""

import concurrent.futures
import io
import json
import os
import threading
import time

import numpy as np
import pytest
from PIL import Image
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from sdfcsg.editor.model import EditorModel
from sdfcsg.editor.server import create_app
from sdfcsg.editor.viewer import Frame

HOLES = os.path.join(os.path.dirname(__file__), "..", "examples", "holes.json")
TOKEN = "test-token-0123456789"
PORT = 8765
ORIGIN = f"http://127.0.0.1:{PORT}"


def _jpeg(color=(128, 64, 32)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), color).save(buf, "JPEG")
    return buf.getvalue()


class FakeViewer:
    """Records what the server asks; frames only when the test emits them."""

    def __init__(self):
        self.submits = []
        self.cameras = []
        self.acks = []
        self.aov = None
        self.resolution = None
        self.camera = {"origin": [4.0, 3.0, 2.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 40.0}
        self.status = {"compiling": False, "job": None, "spp": 1}
        self.fit_calls = []
        self.fit_stopped = threading.Event()
        self.pick_result = [0, 0, 0, 0]
        self.frame_id = 0

    def submit(self, doc, version, structure, values, inputs=0):
        self.submits.append({"doc": doc, "version": version, "structure": structure, "values": values,
                             "inputs": inputs})

    def set_camera(self, camera, interactive=False, inputs=0):
        self.cameras.append((camera, interactive, inputs))
        self.camera = dict(camera)

    def set_aov(self, aov):
        self.aov = aov

    def set_resolution(self, width, height):
        self.resolution = (width, height)

    def ack(self, frame_id):
        self.acks.append(frame_id)

    @staticmethod
    def resolved(value):
        f = concurrent.futures.Future()
        f.set_result(value)
        return f

    def pick(self, x, y):
        return self.resolved(self.pick_result)

    def job(self, fn, *args):
        return self.resolved({"center": [0.0, 0.0, 0.0], "radius": 1.0})

    def export(self, fmt, edge_length):
        return self.resolved(b"solid fake\nendsolid fake\n")

    def screenshot(self):
        return self.resolved(b"\x89PNG fake")

    def compare(self):
        return self.resolved({"volume_iou": 0.99, "sheet_png": b"\x89PNG sheet"})

    def fit(self, targets, keys, iterations=100, lr=0.02, on_progress=None):
        self.fit_calls.append((targets, keys, iterations, lr))
        fut = concurrent.futures.Future()

        def run():
            for i in range(3):
                on_progress(i, 1.0 / (i + 1), {})
            self.fit_stopped.wait(10)
            fut.set_result({"values": {k: 0.75 for k in keys}, "loss": [1.0, 0.5, 0.33]})

        threading.Thread(target=run, daemon=True).start()
        return fut

    def stop_fit(self):
        self.fit_stopped.set()

    def frame(self, inputs=0, color=(128, 64, 32)) -> Frame:
        self.frame_id += 1
        return Frame(self.frame_id, 0, 1, 8, 6, None, _jpeg(color), 1.0, False, False, inputs)


@pytest.fixture
def scene_file(tmp_path):
    p = tmp_path / "holes.json"
    p.write_text(open(HOLES).read())
    return p


@pytest.fixture
def editor(scene_file):
    model = EditorModel(str(scene_file))
    viewer = FakeViewer()
    app = create_app(model, viewer, TOKEN, host="127.0.0.1", port=PORT)
    with TestClient(app, base_url=ORIGIN) as client:
        yield client, model, viewer, app.state.editor


def connect(client, token=TOKEN, origin=ORIGIN, headers=None):
    h = {"origin": origin} if origin is not None else {}
    h.update(headers or {})
    # A full URL: the test client takes the Host header of a websocket from it, not from base_url.
    host = h.pop("host", f"127.0.0.1:{PORT}")
    return client.websocket_connect(f"ws://{host}/ws" + (f"?token={token}" if token is not None else ""), headers=h)


def next_msg(ws, type_, limit=200):
    """The next text message of ``type_`` (frames and other messages in between are skipped)."""
    for _ in range(limit):
        m = ws.receive()
        if m.get("text") is not None:
            d = json.loads(m["text"])
            if d.get("type") == type_:
                return d
        elif m["type"] == "websocket.close":
            raise AssertionError("connection closed")
    raise AssertionError(f"no {type_} message")


def next_frame(ws, limit=200):
    for _ in range(limit):
        m = ws.receive()
        if m.get("bytes") is not None:
            b = m["bytes"]
            n = int.from_bytes(b[:4], "little")
            return json.loads(b[4:4 + n]), b[4 + n:]
    raise AssertionError("no frame")


def param(state, key):
    return next(p for p in state["params"] if p["key"] == key)["value"]


def select_ball(ws):
    ws.send_text(json.dumps({"op": "select", "path": [0, 0, 0, 0], "seq": 1}))
    st = next_msg(ws, "state")
    assert st["selection"] == [0, 0, 0, 0]
    return st


# -- edits ------------------------------------------------------------------------------------------------

def test_edit_undo_redo_reach_the_model_every_tab_and_the_viewer(editor):
    client, model, viewer, _ = editor
    with connect(client) as a, connect(client) as b:
        st = next_msg(a, "state")
        next_msg(b, "state")
        assert st["file"] == "holes.json" and st["version"] == 0
        select_ball(a)
        next_msg(b, "state")
        a.send_text(json.dumps({"op": "set", "key": "ball.radius", "value": 0.9, "seq": 2}))
        st = next_msg(a, "state")
        assert param(st, "ball.radius") == pytest.approx(0.9) and st["dirty"] and st["can_undo"]
        assert param(next_msg(b, "state"), "ball.radius") == pytest.approx(0.9)  # the other tab follows
        assert viewer.submits[-1]["values"]["ball.radius"] == pytest.approx(0.9)
        assert viewer.submits[-1]["version"] == model.version

        b.send_text(json.dumps({"op": "undo", "seq": 1}))
        assert param(next_msg(a, "state"), "ball.radius") == pytest.approx(1.0)
        assert param(next_msg(b, "state"), "ball.radius") == pytest.approx(1.0)
        assert viewer.submits[-1]["values"]["ball.radius"] == pytest.approx(1.0)
        a.send_text(json.dumps({"op": "redo", "seq": 3}))
        assert param(next_msg(b, "state"), "ball.radius") == pytest.approx(0.9)
        assert model.values()["ball.radius"] == pytest.approx(0.9)


def test_structural_edit_and_its_undo(editor):
    client, model, viewer, _ = editor
    with connect(client) as ws:
        st0 = next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "add", "type": "sphere", "parent": None, "seq": 1}))
        st = next_msg(ws, "state")
        assert st["structure"] != st0["structure"]
        names = json.dumps(st["tree"])
        assert '"sphere' in names and st["selection"] is not None
        assert viewer.submits[-1]["structure"] == st["structure"]
        ws.send_text(json.dumps({"op": "undo", "seq": 2}))
        st = next_msg(ws, "state")
        assert st["structure"] == st0["structure"] and st["tree"] == st0["tree"]
        assert viewer.submits[-1]["structure"] == st0["structure"]


@pytest.mark.parametrize("value", [-1.0, "abc", [1, 2, 3], None, True, 1e400])
def test_bad_value_is_an_error_naming_the_key_and_changes_nothing(editor, value):
    client, model, viewer, _ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        v0, n0, doc0 = model.version, len(viewer.submits), model.document()
        text = json.dumps({"op": "set", "key": "ball.radius", "value": value, "seq": 7}) if value != 1e400 else \
            '{"op": "set", "key": "ball.radius", "value": 1e400, "seq": 7}'
        ws.send_text(text)
        err = next_msg(ws, "error")
        assert err["seq"] == 7 and err["key"] == "ball.radius"
        assert err["message"].startswith("ball.radius")
        assert model.version == v0 and len(viewer.submits) == n0 and model.document() == doc0


def test_negative_radius_message_is_the_projects_own(editor):
    client, model, _, _ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "set", "key": "ball.radius", "value": -1, "seq": 1}))
        err = next_msg(ws, "error")
        assert "must be > 0" in err["message"] and "-1" in err["message"]


# -- saving -----------------------------------------------------------------------------------------------

def test_save_writes_the_file_and_clears_dirty(editor, scene_file):
    client, model, _, _ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "set", "key": "ball.radius", "value": 0.7, "seq": 1}))
        assert next_msg(ws, "state")["dirty"]
        ws.send_text(json.dumps({"op": "save", "seq": 2}))
        assert not next_msg(ws, "state")["dirty"]
        res = next_msg(ws, "result")
        assert res["op"] == "save" and res["file"] == "holes.json"
    doc = json.loads(scene_file.read_text())
    ball = doc["body"]["children"][0]["children"][0]["children"][0]["children"][0]
    assert ball["name"] == "ball" and ball["radius"] == pytest.approx(0.7)
    assert sorted(os.listdir(scene_file.parent)) == ["holes.json"]  # no temp or sidecar left


def test_save_is_atomic_a_failed_write_leaves_the_file_as_it_was(editor, scene_file, monkeypatch):
    client, model, _, _ = editor
    before = scene_file.read_bytes()

    def refuse(src, dst):
        raise OSError(28, "No space left on device", str(dst))

    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "set", "key": "ball.radius", "value": 0.7, "seq": 1}))
        next_msg(ws, "state")
        monkeypatch.setattr(os, "replace", refuse)
        ws.send_text(json.dumps({"op": "save", "seq": 2}))
        err = next_msg(ws, "error")
        monkeypatch.undo()
        assert err["seq"] == 2 and "No space left" in err["message"]
        assert model.dirty
    assert scene_file.read_bytes() == before
    assert [n for n in os.listdir(scene_file.parent) if n.endswith(".tmp")] == []


@pytest.mark.parametrize("name", ["../escape.json", "sub/x.json", "/tmp/abs.json", "x.txt", "", 5])
def test_save_as_stays_in_the_folder(editor, scene_file, name):
    client, model, _, _ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "save_as", "name": name, "seq": 3}))
        err = next_msg(ws, "error")
        assert err["seq"] == 3 and err["key"] == "name"
    assert sorted(os.listdir(scene_file.parent)) == ["holes.json"]
    assert not os.path.exists(scene_file.parent.parent / "escape.json")


def test_save_as_writes_a_new_file_beside(editor, scene_file):
    client, model, _, _ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "save_as", "name": "copy.json", "seq": 1}))
        assert next_msg(ws, "state")["file"] == "copy.json"
    assert json.loads((scene_file.parent / "copy.json").read_text())["format"] == "sdfcsg-scene"


# -- security ---------------------------------------------------------------------------------------------

def test_page_and_static_files_need_the_token(editor):
    client, *_ = editor
    assert client.get("/").status_code == 403
    assert client.get("/?token=wrong").status_code == 403
    r = client.get(f"/?token={TOKEN}")
    assert r.status_code == 200 and 'aria-label="viewport"' in r.text
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie
    # The cookie now carries the token for the page's own files.
    assert client.get("/static/editor.js").status_code == 200
    client.cookies.clear()
    assert client.get("/static/editor.js").status_code == 403
    assert client.get(f"/static/editor.js?token={TOKEN}").status_code == 200
    assert client.get(f"/static/..%2Fserver.py?token={TOKEN}").status_code == 404
    assert client.get(f"/static/server.py?token={TOKEN}").status_code == 404


@pytest.mark.parametrize("host", ["evil.example:8765", "127.0.0.1:9999", "localhost.evil.example:8765", ""])
def test_foreign_host_header_is_refused(editor, host):
    client, *_ = editor
    assert client.get(f"/?token={TOKEN}", headers={"host": host}).status_code == 403


@pytest.mark.parametrize("token,origin,headers", [
    (None, ORIGIN, None),                                # no token
    ("wrong", ORIGIN, None),                             # wrong token
    (TOKEN, "http://evil.example", None),                # another site's page
    (TOKEN, f"http://127.0.0.1:{PORT + 1}", None),       # another local server's page
    (TOKEN, None, None),                                 # no Origin at all
    (TOKEN, "http://evil.example:8765", {"host": "evil.example:8765"}),  # DNS rebinding
])
def test_websocket_refuses_without_token_origin_or_host(editor, token, origin, headers):
    from starlette.testclient import WebSocketDenialResponse

    client, model, viewer, _ = editor
    with pytest.raises((WebSocketDenialResponse, WebSocketDisconnect)) as e:
        with connect(client, token=token, origin=origin, headers=headers) as ws:
            ws.send_text(json.dumps({"op": "set", "key": "ball.radius", "value": 0.5}))
            ws.receive()
    if isinstance(e.value, WebSocketDenialResponse):
        assert e.value.status_code == 403
    assert model.version == 0 and viewer.submits == []


def test_wildcard_bind_accepts_address_literals_only(scene_file):
    app = create_app(EditorModel(str(scene_file)), FakeViewer(), TOKEN, host="0.0.0.0", port=PORT)
    with TestClient(app, base_url=ORIGIN) as client:
        ok = client.get(f"/?token={TOKEN}", headers={"host": f"192.168.1.20:{PORT}"})
        assert ok.status_code == 200
        assert client.get(f"/?token={TOKEN}", headers={"host": f"rebound.example:{PORT}"}).status_code == 403


def test_websocket_accepts_the_cookie(editor):
    client, *_ = editor
    client.get(f"/?token={TOKEN}")
    with connect(client, token=None) as ws:
        assert next_msg(ws, "state")["file"] == "holes.json"


# -- robustness -------------------------------------------------------------------------------------------

def test_malformed_huge_and_binary_messages_get_errors_and_the_server_goes_on(editor):
    client, model, viewer, _ = editor
    bad = [
        "not json", "[1, 2]", '"text"', "{}", '{"op": 5}', '{"op": "rm -rf"}', '{"op": "set", "seq": -1}',
        '{"op": "set"}', '{"op": "set", "key": "ball.radius", "value": 0.5, "seq": "x"}',
        "[" * 100_000 + "]" * 100_000,
        json.dumps({"op": "set", "key": "ball.radius", "value": [0.5] * 1_000_000}),
        json.dumps({"op": "select", "path": [0] * 100_000}),
        json.dumps({"op": "rename", "path": [0, 0, 0, 0], "name": {"a": 1}}),
        json.dumps({"op": "camera", "origin": [1, 2], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 40}),
        json.dumps({"op": "camera", "origin": [1, 2, 3], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 400}),
        json.dumps({"op": "resize", "width": 10 ** 9, "height": 4}),
        json.dumps({"op": "pick", "x": "left", "y": 0.5}),
        json.dumps({"op": "export", "format": "exe", "edge_length": 0.02}),
        json.dumps({"op": "export", "format": "stl", "edge_length": 1e-12}),
        json.dumps({"op": "aov", "aov": "/etc/passwd"}),
        json.dumps({"op": "fit_start", "keys": ["ball.radius"], "targets": [{"image": "../../x"}]}),
        json.dumps({"op": "fit_start", "keys": ["nope"], "targets": []}),
        "x" * (2 << 20),
    ]
    with connect(client) as ws:
        next_msg(ws, "state")
        for text in bad:
            t0 = time.monotonic()
            ws.send_text(text)
            err = next_msg(ws, "error")
            assert err["message"], text[:40]
            assert time.monotonic() - t0 < 10, text[:40]
        ws.send_bytes(b"\x00\xff" * 1000)
        assert "binary" in next_msg(ws, "error")["message"]
        # Still serving, nothing changed.
        ws.send_text(json.dumps({"op": "hello"}))
        assert next_msg(ws, "state")["version"] == 0
    assert model.version == 0 and viewer.submits == [] and viewer.resolution is None


# -- frames -----------------------------------------------------------------------------------------------

def test_frames_are_binary_with_a_header_and_one_is_in_flight(editor):
    client, model, viewer, app = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        select_ball(ws)
        ws.send_text(json.dumps({"op": "set", "key": "ball.radius", "value": 0.8, "seq": 41}))
        next_msg(ws, "state")
        g = viewer.submits[-1]["inputs"]
        app.on_frame(viewer.frame(inputs=g))
        header, jpeg = next_frame(ws)
        assert header["inputs"] == 41  # this tab's own sequence number
        assert header["width"] == 8 and "jpeg" not in header
        assert Image.open(io.BytesIO(jpeg)).size == (8, 6)
        # Two more frames before the ack: only the newest comes, and only after the ack.
        app.on_frame(viewer.frame(inputs=g, color=(0, 0, 0)))
        app.on_frame(viewer.frame(inputs=g, color=(255, 255, 255)))
        ws.send_text(json.dumps({"op": "hello"}))
        next_msg(ws, "state")  # no frame came before this reply: still waiting for the ack
        assert viewer.acks == []
        ws.send_text(json.dumps({"op": "ack", "frame": header["id"]}))
        header2, jpeg2 = next_frame(ws)
        assert header2["id"] == viewer.frame_id
        assert np.asarray(Image.open(io.BytesIO(jpeg2))).mean() > 200
        assert viewer.acks == [header["id"]]


def test_a_frame_finished_before_the_server_runs_is_not_lost(scene_file):
    # serve() submits the document before uvicorn starts the app: a fast first frame arrives
    # while there is no event loop yet; the viewer renders nothing more until it is acked.
    model, viewer = EditorModel(str(scene_file)), FakeViewer()
    app = create_app(model, viewer, TOKEN, host="127.0.0.1", port=PORT)
    app.state.editor.on_frame(viewer.frame())
    with TestClient(app, base_url=ORIGIN) as client, connect(client) as ws:
        header, _ = next_frame(ws)
        assert header["id"] == 1
        ws.send_text(json.dumps({"op": "ack", "frame": 1}))
        ws.send_text(json.dumps({"op": "hello"}))
        next_msg(ws, "state")
        assert viewer.acks == [1]


def test_camera_is_relayed_to_the_viewer_and_the_other_tabs(editor):
    client, model, viewer, _ = editor
    cam = {"origin": [5.0, 0.0, 1.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "fov": 35.0}
    with connect(client) as a, connect(client) as b:
        next_msg(a, "camera")
        next_msg(b, "camera")
        a.send_text(json.dumps({"op": "camera", **cam, "interactive": True, "seq": 5}))
        got = next_msg(b, "camera")
        assert got["origin"] == cam["origin"] and got["fov"] == 35.0
        assert viewer.cameras[-1][0] == cam and viewer.cameras[-1][1] is True
    assert model.version == 0  # the camera is not a document change


def test_a_flood_of_jobs_queues_one_of_each_kind(editor):
    client, model, viewer, _ = editor
    pending = concurrent.futures.Future()
    calls = []

    def slow_export(fmt, edge_length):
        calls.append(fmt)
        return pending

    viewer.export = slow_export
    with connect(client) as ws:
        next_msg(ws, "state")
        for i in range(50):
            ws.send_text(json.dumps({"op": "export", "format": "stl", "edge_length": 0.05, "seq": i}))
        for _ in range(49):
            assert "already running" in next_msg(ws, "error")["message"]
        assert calls == ["stl"]
        pending.set_result(b"solid x\nendsolid x\n")
        assert next_msg(ws, "result")["op"] == "export"
        ws.send_text(json.dumps({"op": "export", "format": "obj", "edge_length": 0.05, "seq": 99}))
        ws.send_text(json.dumps({"op": "hello"}))
        next_msg(ws, "state")
        assert calls == ["stl", "obj"]


def test_pick_selects_the_occurrence(editor):
    client, model, viewer, _ = editor
    viewer.pick_result = [0, 0, 0, 1]
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "pick", "x": 0.5, "y": 0.5, "seq": 1}))
        st = next_msg(ws, "state")
        assert st["selection"] == [0, 0, 0, 1] and any(p["key"].startswith("cube.") for p in st["params"])
    assert model.version == 0


# -- downloads, uploads, fit --------------------------------------------------------------------------------

def test_export_and_screenshot_are_downloads_that_need_the_token(editor):
    client, *_ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "export", "format": "stl", "edge_length": 0.05, "seq": 1}))
        res = next_msg(ws, "result")
        assert res["op"] == "export" and res["name"] == "holes.stl"
        ws.send_text(json.dumps({"op": "screenshot", "seq": 2}))
        shot = next_msg(ws, "result")
        ws.send_text(json.dumps({"op": "compare", "seq": 3}))
        cmp_ = next_msg(ws, "result")
    client.cookies.clear()
    assert client.get(res["url"]).status_code == 403
    r = client.get(res["url"] + f"?token={TOKEN}")
    assert r.status_code == 200 and r.content.startswith(b"solid fake")
    assert "attachment" in r.headers["content-disposition"]
    assert client.get(shot["url"] + f"?token={TOKEN}").content.startswith(b"\x89PNG")
    assert cmp_["figures"] == {"volume_iou": 0.99}
    assert client.get(cmp_["sheet"] + f"?token={TOKEN}").content == b"\x89PNG sheet"
    assert client.get(f"/download/nothing?token={TOKEN}").status_code == 404


def test_upload_accepts_images_only(editor):
    client, *_ = editor
    buf = io.BytesIO()
    Image.new("RGB", (16, 12), (255, 0, 0)).save(buf, "PNG")
    assert client.post("/upload", content=buf.getvalue()).status_code == 403
    r = client.post(f"/upload?token={TOKEN}", content=buf.getvalue())
    assert r.status_code == 200 and r.json()["width"] == 16 and r.json()["height"] == 12
    r = client.post(f"/upload?token={TOKEN}", content=b"#!/bin/sh\necho hi\n")
    assert r.status_code == 400 and "not an image" in r.json()["error"]
    r = client.post(f"/upload?token={TOKEN}", content=b"\0" * (33 << 20))
    assert r.status_code == 413


def test_fit_runs_reports_progress_and_ends_as_one_undoable_edit(editor):
    client, model, viewer, app = editor
    buf = io.BytesIO()
    Image.new("RGB", (16, 12), (200, 200, 200)).save(buf, "PNG")
    uid = client.post(f"/upload?token={TOKEN}", content=buf.getvalue()).json()["id"]
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "fit_start", "keys": ["ball.radius"], "iterations": 20, "lr": 0.01,
                                 "targets": [{"image": uid, "camera": "view"}], "seq": 1}))
        losses = []
        while len(losses) < 3:
            m = next_msg(ws, "fit")
            if m["loss"] is not None:
                losses.append(m["loss"])
        assert losses == pytest.approx([1.0, 0.5, 1 / 3])
        targets, keys, iterations, lr = viewer.fit_calls[0]
        assert keys == ["ball.radius"] and iterations == 20 and lr == 0.01
        assert targets[0][0] == viewer.camera and targets[0][1].shape == (12, 16, 3)
        ws.send_text(json.dumps({"op": "fit_stop", "seq": 2}))
        st = next_msg(ws, "state")
        assert model.values()["ball.radius"] == pytest.approx(0.75) and st["can_undo"]
        ws.send_text(json.dumps({"op": "undo", "seq": 3}))
        next_msg(ws, "state")
        assert model.values()["ball.radius"] == pytest.approx(1.0)


def test_edit_command_reports_a_bad_scene_in_one_line(tmp_path, capsys):
    from sdfcsg.cli import main

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": -1}}))
    assert main(["edit", str(bad), "--no-browser"]) == 2
    err = capsys.readouterr().err
    assert "sdfcsg edit: error:" in err and "radius" in err and "must be > 0" in err
    assert main(["edit", str(bad), "--no-browser", "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err


def test_the_real_server_refuses_foreign_pages_and_survives_oversized_messages(scene_file):
    """``sdfcsg edit`` under uvicorn: a wrong Origin or token gets HTTP 403 at the handshake; a
    message over the size limit ends that connection only; the next tab is served."""
    import subprocess
    import sys

    ws_client = pytest.importorskip("websockets.sync.client")
    from websockets.exceptions import ConnectionClosed, InvalidStatus

    proc = subprocess.Popen([sys.executable, "-m", "sdfcsg.cli", "edit", str(scene_file), "--no-browser"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        line = ""
        for _ in range(200):
            line = proc.stdout.readline()
            if "sdfcsg edit: http://" in line or not line:
                break
        url = line.split("sdfcsg edit: ")[1].strip()
        host, token = url.split("//")[1].split("/")[0], url.split("token=")[1]
        good = f"ws://{host}/ws?token={token}"
        for uri, origin in [(good, "http://evil.example"), (f"ws://{host}/ws?token=nope", f"http://{host}")]:
            with pytest.raises(InvalidStatus) as e:
                ws_client.connect(uri, origin=origin, open_timeout=20)
            assert e.value.response.status_code == 403
        with ws_client.connect(good, origin=f"http://{host}", open_timeout=20, max_size=None) as ws:
            assert json.loads(ws.recv(timeout=30))["type"] == "state"
            ws.send("x" * (4 << 20))
            with pytest.raises(ConnectionClosed):
                for _ in range(1000):
                    ws.recv(timeout=30)
        with ws_client.connect(good, origin=f"http://{host}", open_timeout=20, max_size=None) as ws:
            ws.send(json.dumps({"op": "hello"}))
            assert json.loads(ws.recv(timeout=30))["type"] == "state"
    finally:
        proc.terminate()
        proc.wait(20)


def test_a_new_scene_is_saved_under_a_name_in_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    model = EditorModel(None)
    app = create_app(model, FakeViewer(), TOKEN, host="127.0.0.1", port=PORT)
    with TestClient(app, base_url=ORIGIN) as client, connect(client) as ws:
        assert next_msg(ws, "state")["file"] is None
        ws.send_text(json.dumps({"op": "save", "seq": 1}))
        assert next_msg(ws, "error")["key"] == "name"  # the page then asks for a name
        ws.send_text(json.dumps({"op": "save_as", "name": "new.json", "seq": 2}))
        assert next_msg(ws, "state")["file"] == "new.json"
    assert json.loads((tmp_path / "new.json").read_text())["body"]["type"] == "sphere"


def test_a_diverging_fit_sends_valid_json(editor):
    client, model, viewer, _ = editor

    def fit(targets, keys, iterations=100, lr=0.02, on_progress=None):
        on_progress(0, float("nan"), {})
        f = concurrent.futures.Future()
        f.set_result({"values": {}, "loss": [float("nan"), float("inf")]})
        return f

    viewer.fit = fit
    buf = io.BytesIO()
    Image.new("RGB", (4, 4)).save(buf, "PNG")
    uid = client.post(f"/upload?token={TOKEN}", content=buf.getvalue()).json()["id"]

    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in a message"))

    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "fit_start", "keys": ["ball.radius"], "targets": [{"image": uid}], "seq": 1}))
        seen = []
        while not any(m.get("type") == "result" for m in seen):
            m = ws.receive()
            if m.get("text") is not None:
                seen.append(strict(m["text"]))
        assert {"type": "fit", "iteration": 0, "loss": None} in seen
        assert seen[-1]["loss"] == [None, None]


class JobViewer(FakeViewer):
    """Runs the server's jobs in place, as the real viewer does on its worker thread."""

    def job(self, fn, *args):
        return self.resolved(fn(*args))


def test_frame_all_bounds_are_the_bodys_and_finite_with_a_half_space(tmp_path):
    doc = json.load(open(HOLES))
    plane = {"type": "plane", "normal": [0, 0, 1], "offset": -1.0}
    bounds = []
    for body in (doc["body"], {"type": "union", "children": [doc["body"], plane]}):
        path = tmp_path / "scene.json"
        path.write_text(json.dumps({**doc, "body": body}))
        app = create_app(EditorModel(str(path)), JobViewer(), TOKEN, host="127.0.0.1", port=PORT)
        with TestClient(app, base_url=ORIGIN) as client, connect(client) as ws:
            next_msg(ws, "state")
            ws.send_text(json.dumps({"op": "frame_all", "seq": 1}))
            bounds.append(next_msg(ws, "result"))
    b = bounds[0]  # the cube (side 1.6) bounds the ball-and-cube intersection
    assert b["center"] == pytest.approx([0, 0, 0]) and b["radius"] == pytest.approx(0.8 * 3 ** 0.5, rel=1e-3)
    b = bounds[1]
    assert all(np.isfinite(b["center"])) and 0 < b["radius"] < 10


def test_frame_all_replies_with_the_bounds(editor):
    client, *_ = editor
    with connect(client) as ws:
        next_msg(ws, "state")
        ws.send_text(json.dumps({"op": "frame_all", "seq": 4}))
        res = next_msg(ws, "result")
        assert res["op"] == "frame_all" and res["seq"] == 4 and res["radius"] == 1.0


def test_viewer_status_reaches_every_tab(editor):
    client, model, viewer, app = editor
    with connect(client) as a, connect(client) as b:
        next_msg(a, "state")
        next_msg(b, "state")
        app.on_status({"compiling": True, "job": None, "spp": 1, "error": None})  # as from the worker
        for ws in (a, b):
            m = next_msg(ws, "status")
            while not m["compiling"]:
                m = next_msg(ws, "status")
            assert m["job"] is None
