"""The editor's document model (sdfcsg.editor.model): ops, undo/redo, refusals, files."""

import json
import math
import os
import shutil

import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.editor.model import EditError, EditorModel

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")


@pytest.fixture
def holes(tmp_path):
    p = tmp_path / "holes.json"
    shutil.copy(os.path.join(EXAMPLES, "holes.json"), p)
    return EditorModel(str(p))


def write_scene(tmp_path, body, name="scene.json", **kw):
    p = tmp_path / name
    sc.save_scene(sc.Scene(body=body, **kw), str(p))
    return str(p)


@pytest.fixture
def parts(tmp_path):
    """union(a, translate(b), difference(c, d)), all named."""
    body = sc.union(sc.sphere(0.5, name="a"),
                    sc.box(0.4, center=(0.1, 0, 0), name="b").translate((1, 2, 3), name="move"),
                    sc.difference(sc.box(1.0, name="c"), sc.cylinder(0.2, 2.0, name="d"), name="cut"),
                    name="all")
    return EditorModel(write_scene(tmp_path, body))


def snapshot(m):
    return (m.document(), m.version, m.structure, m.values(), m.selection, m.dirty,
            json.dumps(m.state(), sort_keys=True))


def refused(m, op, key, contains=None):
    """``op`` raises EditError naming ``key`` and changes nothing."""
    before = snapshot(m)
    with pytest.raises(EditError) as e:
        m.apply(op)
    assert e.value.key == key, (str(e.value), e.value.key)
    if contains is not None:
        assert contains in str(e.value)
    assert snapshot(m) == before
    return str(e.value)


def node_at(doc, path):
    d = doc["body"]
    for i in path:
        d = d["children"][i] if "children" in d else [d["child"]][i]
    return d


def all_dicts(d):
    yield d
    for c in d.get("children", [d["child"]] if "child" in d else []):
        yield from all_dicts(c)


def by_name(doc, name):
    return [d for d in all_dicts(doc["body"]) if d.get("name") == name]


# ---------------------------------------------------------------------------------------------
# Opening, state
# ---------------------------------------------------------------------------------------------

def test_new_scene_without_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = EditorModel()
    assert m.path is None and m.folder == str(tmp_path) and m.sidecar_path is None
    doc = m.document()
    assert doc["body"]["type"] == "sphere" and doc["body"]["name"] == "sphere"
    assert not m.dirty and m.state()["file"] is None
    with pytest.raises(EditError) as e:
        m.save()
    assert e.value.key == "name"
    assert m.autosave() is None
    path = m.save("new.json")
    assert path == str(tmp_path / "new.json") and m.path == path
    assert sc.scene_to_dict(sc.load_scene(path))["body"]["name"] == "sphere"


def test_new_scene_at_missing_path(tmp_path):
    p = tmp_path / "fresh.json"
    m = EditorModel(str(p))
    assert not p.exists() and m.path == str(p)
    assert m.sidecar_path == str(tmp_path / ".fresh.json.autosave.json")
    m.apply({"op": "set", "key": "sphere.radius", "value": 0.5})
    m.save()
    assert sc.load_scene(str(p)).body.params()["sphere.radius"][0] == 0.5
    with pytest.raises(FileNotFoundError):
        EditorModel(str(tmp_path / "nope" / "x.json"))


def test_bad_file_raises_scene_error(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": -1}}')
    with pytest.raises(sc.SceneError, match="radius"):
        EditorModel(str(p))


def test_state_shape(holes):
    st = holes.state()
    json.dumps(st)
    assert st["file"] == "holes.json" and st["dirty"] is False and st["version"] == 0
    assert st["can_undo"] is False and st["can_redo"] is False and st["selection"] is None
    assert st["params"] == [] and st["fields"] == [] and st["main"] is None
    assert st["recovery"] is None
    assert set(st["catalogue"]) == {"primitives", "booleans", "transforms", "modifiers"}
    assert "sphere" in st["catalogue"]["primitives"] and "union" not in st["catalogue"]["primitives"]
    assert st["catalogue"]["booleans"] == ["union", "intersection", "difference"]
    assert set(st["lights"]) == {"env", "direction", "irradiance"}
    tree = st["tree"]
    assert tree["type"] == "difference" and tree["path"] == [] and tree["name"] is None
    ball = tree["children"][0]["children"][0]["children"][0]["children"][0]
    assert ball == {"label": "ball", "name": "ball", "key": "ball", "type": "sphere", "path": [0, 0, 0, 0],
                    "shared": False, "smooth": False, "children": []}
    holes_items = []

    def visit(t):
        if t["name"] == "hole":
            holes_items.append(t)
        for c in t["children"]:
            visit(c)

    visit(tree)
    assert len(holes_items) == 3 and all(t["shared"] for t in holes_items)
    assert {tuple(t["path"]) for t in holes_items} == {(0, 0, 1), (0, 1, 0), (1, 0)}


def test_state_of_selection(holes):
    holes.apply({"op": "select", "path": [0, 0, 0, 0]})
    st = holes.state()
    assert st["selection"] == [0, 0, 0, 0] and holes.version == 0
    assert st["main"] == "ball.radius"
    radius, center, albedo = st["params"]
    assert radius["key"] == "ball.radius" and radius["kind"] == "scalar" and radius["value"] == 1.0
    assert 0 < radius["min"] < 0.01 and radius["max"] >= 4.0 and radius["step"] > 0
    assert center == {"key": "ball.center", "name": "center", "kind": "vec3", "value": [0.0, 0.0, 0.0]}
    assert albedo["kind"] == "color" and albedo["value"] == [0.8, 0.8, 0.78]
    assert st["fields"] == []
    holes.apply({"op": "select", "path": [1]})
    st = holes.state()
    assert st["main"] == "rotate1.angle"
    assert st["fields"] == [{"key": "rotate1.axis", "name": "axis", "kind": "vec3", "value": [0.0, 1.0, 0.0]}]
    holes.apply({"op": "select", "path": []})
    assert [f["key"] for f in holes.state()["fields"]] == ["difference0.k"]
    holes.apply({"op": "select", "path": None})
    assert holes.state()["params"] == []


def test_state_json(holes):
    holes.apply({"op": "select", "path": [1, 0]})
    assert json.loads(holes.state_json(type="state")) == {"type": "state", **holes.state()}


def test_gizmo(parts):
    assert parts.state()["gizmo"] is None
    parts.apply({"op": "select", "path": [1]})
    g = parts.state()["gizmo"]
    assert g["key"] == "move.offset" and np.allclose(g["origin"], [1.1, 2, 3]) and np.allclose(g["matrix"], np.eye(3))
    parts.apply({"op": "select", "path": [1, 0]})
    assert parts.state()["gizmo"]["key"] == "b.center"
    parts.apply({"op": "wrap", "path": [1], "type": "rotate"})
    parts.apply({"op": "set", "key": "rotate0.angle", "value": 90.0})
    parts.apply({"op": "select", "path": [1, 0, 0]})
    g = parts.state()["gizmo"]
    assert g["key"] == "b.center" and np.allclose(g["origin"], [-2.0, 1.1, 3.0], atol=1e-6)
    assert np.allclose(np.array(g["matrix"]) @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    parts.apply({"op": "select", "path": []})
    assert parts.state()["gizmo"]["key"] is None


def test_values_and_document_are_copies(holes):
    v = holes.values()
    v["ball.radius"] = 5.0
    v["ball.center"][0] = 9.0
    d = holes.document()
    d["body"]["type"] = "union"
    assert holes.values()["ball.radius"] == 1.0 and holes.values()["ball.center"] == [0.0, 0.0, 0.0]
    assert holes.document()["body"]["type"] == "difference"
    st = holes.state()
    st["tree"]["children"].clear()
    assert holes.state()["tree"]["children"]


# ---------------------------------------------------------------------------------------------
# Parameter edits
# ---------------------------------------------------------------------------------------------

def test_set_and_undo_redo(holes):
    doc0 = holes.document()
    assert holes.apply({"op": "set", "key": "ball.radius", "value": 0.9}) == {"structural": False}
    assert holes.version == 1 and holes.dirty and holes.values()["ball.radius"] == 0.9
    assert node_at(holes.document(), [0, 0, 0, 0])["radius"] == 0.9
    assert holes.state()["can_undo"]
    s = holes.structure
    assert holes.undo() and holes.version == 2 and not holes.dirty
    assert holes.document() == doc0 and holes.structure == s
    assert not holes.undo()
    assert holes.redo() and holes.values()["ball.radius"] == 0.9 and holes.version == 3
    assert not holes.redo()


def test_set_shared_node_changes_every_occurrence(holes):
    holes.apply({"op": "set", "key": "hole.center", "value": [0.1, 0.0, 0.0]})
    occ = by_name(holes.document(), "hole")
    assert len(occ) == 3 and all(d["center"] == [0.1, 0.0, 0.0] for d in occ)
    # the document loads as it is (copies of one shared node stay identical)
    body = sc.scene_from_dict(holes.document()).body
    assert body.params()["hole.center"].x[0] == pytest.approx(0.1)


def test_document_reloads_to_the_same_values(holes):
    holes.apply({"op": "set_values", "values": {"ball.radius": 0.7, "cube.albedo": [0.1, 0.2, 0.3],
                                                "rotate0.angle": 725.0}})
    body = sc.scene_from_dict(holes.document()).body
    vals = holes.values()
    assert vals["rotate0.angle"] == 5.0  # the node's own rule (reduced modulo 360)
    for k, v in body.params().items():
        # the same float32 values (the model shows them in their shortest decimal form)
        assert np.array_equal(np.float32(sc.program.nodes.to_numpy(v)), np.float32(vals[k]))


@pytest.mark.parametrize("value", [-1.0, 0.0, "0.5", "abc", None, True, float("nan"), float("inf"), 1e40,
                                   [1.0, 2.0], [0.5] * 10**6, {"x": 1}, 10**400, 1e-13])
def test_bad_scalar_refused(holes, value):
    msg = refused(holes, {"op": "set", "key": "ball.radius", "value": value}, "ball.radius")
    assert msg.startswith("ball.radius")


def test_bad_value_message_is_the_projects(holes):
    msg = refused(holes, {"op": "set", "key": "ball.radius", "value": -1}, "ball.radius")
    assert msg == "ball.radius: must be > 0, got -1.0"


@pytest.mark.parametrize("value", [[1.0, 2.0], [1.0, "a", 3.0], [float("nan"), 0.0, 0.0], "abc", 5.0, None,
                                   [[1.0], 2.0, 3.0], [2e18, 0.0, 0.0], list(range(10**5))])
def test_bad_vector_refused(holes, value):
    refused(holes, {"op": "set", "key": "ball.center", "value": value}, "ball.center")


def test_bad_colour_refused(holes):
    refused(holes, {"op": "set", "key": "ball.albedo", "value": [1.5, 0.0, 0.0]}, "ball.albedo", "[0, 1]")


def test_cross_parameter_rule(tmp_path):
    m = EditorModel(write_scene(tmp_path, sc.torus(1.0, 0.25, name="ring")))
    refused(m, {"op": "set", "key": "ring.minor_radius", "value": 1.5}, "ring.minor_radius", "major_radius")
    refused(m, {"op": "set_values", "values": {"ring.major_radius": 0.2}}, "ring.minor_radius")


@pytest.mark.parametrize("key,expect", [("nope.radius", "nope.radius"), ("ball.nope", "ball.nope"),
                                        ("ball", "ball"), (5, "key"), (None, "key"), ("x" * 10**6, "key"),
                                        (["ball.radius"], "key")])
def test_bad_key_refused(holes, key, expect):
    refused(holes, {"op": "set", "key": key, "value": 1.0}, expect)


def test_no_change_is_no_step(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 1.0})
    assert holes.version == 0 and not holes.dirty and not holes.state()["can_undo"]


def test_drag_group_is_one_step(holes):
    for i in range(20):
        holes.apply({"op": "set", "key": "ball.radius", "value": 1.0 - 0.01 * (i + 1), "group": "drag-1"})
    assert holes.version == 20 and holes.values()["ball.radius"] == pytest.approx(0.8)
    for i in range(5):
        holes.apply({"op": "set", "key": "ball.radius", "value": 0.7 - 0.01 * i, "group": "drag-2"})
    holes.apply({"op": "set", "key": "cube.size", "value": [1.0, 1.0, 1.0]})
    holes.apply({"op": "set", "key": "cube.size", "value": [1.2, 1.0, 1.0]})
    assert holes.undo() and holes.values()["cube.size"] == [1.0, 1.0, 1.0]
    assert holes.undo() and holes.values()["cube.size"] == [1.6, 1.6, 1.6]
    assert holes.undo() and holes.values()["ball.radius"] == pytest.approx(0.8)
    assert holes.undo() and holes.values()["ball.radius"] == 1.0
    assert not holes.state()["can_undo"] and not holes.dirty


def test_group_does_not_merge_across_other_edits(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.9, "group": "g"})
    holes.apply({"op": "set", "key": "cube.size", "value": [1.0, 1.0, 1.0]})
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.8, "group": "g"})
    holes.undo()
    assert holes.values()["ball.radius"] == 0.9
    holes.undo()
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.8, "group": "g"})  # after an undo: new step
    holes.undo()
    assert holes.values()["ball.radius"] == 0.9


def test_a_refused_value_inside_a_drag_keeps_the_step(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.9, "group": "g"})
    refused(holes, {"op": "set", "key": "ball.radius", "value": -0.1, "group": "g"}, "ball.radius")
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5, "group": "g"})
    holes.undo()
    assert holes.values()["ball.radius"] == 1.0


def test_bad_group_refused(holes):
    refused(holes, {"op": "set", "key": "ball.radius", "value": 0.5, "group": ["g"]}, "group")
    refused(holes, {"op": "set", "key": "ball.radius", "value": 0.5, "group": 10**5000}, "group")
    refused(holes, {"op": "set", "key": "ball.radius", "value": 0.5, "group": True}, "group")
    refused(holes, {"op": "set", "key": "ball.radius", "value": 0.5, "group": "g" * 10**5}, "group")


def test_set_values_is_one_step(holes):
    vals = {"ball.radius": 0.8, "cube.size": [1.5, 1.5, 1.5], "hole.radius": 0.3}
    holes.apply({"op": "set_values", "values": vals})
    assert {k: holes.values()[k] for k in vals} == vals and holes.version == 1
    holes.undo()
    assert holes.values()["ball.radius"] == 1.0 and holes.values()["hole.radius"] == 0.4


def test_set_values_takes_numpy_values(holes):
    holes.apply({"op": "set_values", "values": {"ball.radius": np.float32(0.75),
                                                "ball.center": np.array([0.1, 0.0, 0.0], dtype=np.float32)}})
    assert holes.values()["ball.radius"] == 0.75 and holes.values()["ball.center"] == [0.1, 0.0, 0.0]
    refused(holes, {"op": "set", "key": "ball.center", "value": np.zeros((3, 3))}, "ball.center")


def test_set_values_all_or_nothing(holes):
    refused(holes, {"op": "set_values", "values": {"ball.radius": 0.8, "hole.radius": -1.0}}, "hole.radius")
    refused(holes, {"op": "set_values", "values": {"ball.radius": 0.8, "x.y": 1.0}}, "x.y")
    refused(holes, {"op": "set_values", "values": [("ball.radius", 0.8)]}, "values")
    refused(holes, {"op": "set_values", "values": {f"k{i}.r": 1.0 for i in range(20000)}}, "values")


# ---------------------------------------------------------------------------------------------
# Lights
# ---------------------------------------------------------------------------------------------

def test_lights(holes):
    assert "lights" not in holes.document()
    holes.apply({"op": "lights", "env": 0.3})
    lights = holes.document()["lights"]
    assert [x["type"] for x in lights] == ["constant", "directional"]
    assert lights[0]["radiance"] == 0.3 and holes.state()["lights"]["env"] == 0.3
    s = holes.structure
    holes.apply({"op": "lights", "direction": [0, 0, -1], "irradiance": 2.0})
    st = holes.state()["lights"]
    assert st == {"env": 0.3, "direction": [0.0, 0.0, -1.0], "irradiance": 2.0}
    assert holes.structure == s and holes.version == 2
    sc.scene_from_dict(holes.document())
    holes.undo()
    holes.undo()
    assert "lights" not in holes.document()


@pytest.mark.parametrize("op,key", [({"env": -1}, "env"), ({"env": "x"}, "env"), ({"irradiance": float("nan")},
                                    "irradiance"), ({"direction": [0, 0, 0]}, "direction"),
                                    ({"direction": [1] * 10**6}, "direction"), ({"direction": 1.0}, "direction"),
                                    ({"env": 0.5, "direction": "up"}, "direction")])
def test_bad_lights_refused(holes, op, key):
    refused(holes, {"op": "lights", **op}, key)


# ---------------------------------------------------------------------------------------------
# Structural edits
# ---------------------------------------------------------------------------------------------

def test_add_to_root_and_to_a_boolean(holes, parts):
    r = holes.apply({"op": "add", "type": "sphere", "parent": None})
    assert r == {"structural": True}
    doc = holes.document()
    assert doc["body"]["type"] == "union" and doc["body"]["children"][1]["name"] == "sphere1"
    assert holes.selection == [1] and holes.state()["main"] == "sphere1.radius"
    holes.apply({"op": "add", "type": "box", "parent": None})  # root is a hard union now: appended
    doc = holes.document()
    assert len(doc["body"]["children"]) == 3 and doc["body"]["children"][2]["name"] == "box1"
    holes.apply({"op": "add", "type": "sphere", "parent": None})
    assert holes.document()["body"]["children"][3]["name"] == "sphere2"
    parts.apply({"op": "add", "type": "cone", "parent": []})
    assert parts.selection == [3] and node_at(parts.document(), [3])["type"] == "cone"


def _world_box(model, path):
    """The world box of the node at ``path`` (its bounds through the transforms above it)."""
    body = sc.scene_from_dict(model.document()).body
    chain, node = [], body
    for i in path:
        chain.append(node)
        node = node.children[i]
    lo, hi = node.bounds()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for t in reversed(chain):
        if isinstance(t, sc.Translate):
            corners = corners + np.asarray(t.to_dict()["offset"])
    return corners.min(axis=0), corners.max(axis=0)


def test_add_places_beside_the_selection(parts):
    # box b at (0.1, 0, 0) inside translate (1, 2, 3): the new sphere touches its box on the +x side.
    parts.apply({"op": "select", "path": [1, 0]})
    blo, bhi = _world_box(parts, [1, 0])
    for parent in (None, []):
        parts.apply({"op": "select", "path": [1, 0]})
        parts.apply({"op": "add", "type": "sphere", "parent": parent})
        slo, shi = _world_box(parts, parts.selection)
        assert slo[0] == pytest.approx(bhi[0], abs=1e-6)
        assert np.allclose(0.5 * (slo + shi)[1:], 0.5 * (blo + bhi)[1:])
    # Without a selection: beside the whole body.
    parts.apply({"op": "select", "path": None})
    lo, hi = sc.scene_from_dict(parts.document()).body.bounds()
    parts.apply({"op": "add", "type": "capsule", "parent": None})
    clo, chi = _world_box(parts, parts.selection)
    assert clo[0] == pytest.approx(hi[0], abs=1e-6) and np.allclose(0.5 * (clo + chi)[1:], 0.5 * (lo + hi)[1:])


@pytest.mark.parametrize("op,key", [({"type": "union"}, "type"), ({"type": "nope"}, "type"), ({"type": 3}, "type"),
                                    ({"type": "sphere", "parent": [2]}, "parent"),
                                    ({"type": "sphere", "parent": [0]}, "parent"),
                                    ({"type": "sphere", "parent": [7]}, "parent"),
                                    ({"type": "sphere", "parent": "root"}, "parent")])
def test_bad_add_refused(parts, op, key):
    refused(parts, {"op": "add", **op}, key)


WRAPS = ["union", "intersection", "difference", "translate", "rotate", "scale", "mirror", "round", "shell"]


@pytest.mark.parametrize("kind", WRAPS)
def test_wrap(parts, kind):
    doc0, s0 = parts.document(), parts.structure
    assert parts.apply({"op": "wrap", "path": [0], "type": kind}) == {"structural": True}
    doc = parts.document()
    w = node_at(doc, [0])
    assert w["type"] == kind and parts.selection == [0] and parts.structure != s0
    kids = w.get("children", [w.get("child")])
    assert kids[0]["name"] == "a"
    if kind in ("union", "intersection", "difference"):
        assert kids[1]["type"] == "sphere" and kids[1]["name"] == "sphere1" and "k" not in w
        assert kids[1]["center"] != kids[0]["center"]
    expect = {"translate": ("offset", [0.0, 0.0, 0.0]), "rotate": ("angle", 0.0), "scale": ("factor", 1.0),
              "mirror": ("axis", [1.0, 0.0, 0.0]), "round": ("radius", 0.05), "shell": ("thickness", 0.05)}
    if kind in expect:
        field, value = expect[kind]
        assert w[field] == pytest.approx(value)  # 0.05 of the unit ball's size
    sc.scene_from_dict(doc)
    parts.undo()
    assert parts.document() == doc0 and parts.structure == s0
    parts.redo()
    assert parts.document() == doc


def test_wrap_smooth_with_type(parts):
    parts.apply({"op": "wrap", "path": [2, 1], "type": "union", "k": 0.1, "with": "box"})
    w = node_at(parts.document(), [2, 1])
    assert w["k"] == pytest.approx(0.1) and w["children"][1]["type"] == "box"
    st = parts.state()
    assert st["tree"]["children"][2]["children"][1]["smooth"] is True
    assert "union0.k" in [p["key"] for p in st["params"]] and st["main"] == "union0.k"


def test_wrap_root_and_shared_occurrence(holes):
    holes.apply({"op": "wrap", "path": [], "type": "scale"})
    assert holes.document()["body"]["type"] == "scale" and holes.selection == []
    holes.undo()
    holes.apply({"op": "wrap", "path": [1, 0], "type": "translate"})  # one occurrence of the shared hole
    doc = holes.document()
    assert node_at(doc, [1, 0])["type"] == "translate" and node_at(doc, [1, 0, 0])["name"] == "hole"
    assert node_at(doc, [0, 0, 1])["type"] == "cylinder"
    assert len(by_name(doc, "hole")) == 3


@pytest.mark.parametrize("op,key", [({"type": "box"}, "type"), ({"type": None}, "type"),
                                    ({"type": "union", "k": -1.0}, "k"), ({"type": "union", "k": "smooth"}, "k"),
                                    ({"type": "union", "with": "union"}, "with"),
                                    ({"type": "union", "with": 5}, "with"),
                                    ({"type": "union", "path": [9]}, "path"),
                                    ({"type": "union", "path": None}, "path")])
def test_bad_wrap_refused(parts, op, key):
    refused(parts, {"op": "wrap", "path": [0], **op}, key)


def test_delete(parts):
    parts.apply({"op": "delete", "path": [2, 1]})  # the difference is left with one child: replaced by it
    doc = parts.document()
    assert node_at(doc, [2])["name"] == "c" and parts.selection is None
    parts.apply({"op": "delete", "path": [1, 0]})  # the translate's only child: the translate goes too
    doc = parts.document()
    assert [c["name"] for c in doc["body"]["children"]] == ["a", "c"]
    parts.apply({"op": "delete", "path": [0]})
    assert parts.document()["body"]["name"] == "c"
    refused(parts, {"op": "delete", "path": []}, "path")
    for _ in range(3):
        parts.undo()
    assert len(parts.document()["body"]["children"]) == 3


def test_delete_last_primitive_refused(tmp_path):
    m = EditorModel(write_scene(tmp_path, sc.sphere(name="s").translate((1, 0, 0)).scale(2.0)))
    refused(m, {"op": "delete", "path": [0, 0]}, "path")
    refused(m, {"op": "delete", "path": []}, "path")


def test_delete_shared_occurrence(holes):
    holes.apply({"op": "delete", "path": [1]})
    doc = holes.document()
    assert len(by_name(doc, "hole")) == 2
    holes.apply({"op": "delete", "path": [0, 1]})  # its difference is replaced by the intersection
    assert len(by_name(holes.document(), "hole")) == 1
    assert holes.document()["body"]["children"][0]["type"] == "intersection"
    assert holes.state()["tree"]["children"][1]["children"][0]["shared"] is False


def test_duplicate(parts):
    parts.apply({"op": "duplicate", "path": [0]})  # in a union: inserted after it
    doc = parts.document()
    assert [c.get("name") for c in doc["body"]["children"]] == ["a", "a1", "move", "cut"]
    assert parts.selection == [1] and node_at(doc, [1])["radius"] == 0.5
    parts.apply({"op": "duplicate", "path": [3, 1]})  # in a difference: wrapped in a union
    doc = parts.document()
    u = node_at(doc, [3, 1])
    assert u["type"] == "union" and [c["name"] for c in u["children"]] == ["d", "d1"]
    assert parts.selection == [3, 1, 1]
    parts.apply({"op": "duplicate", "path": [2]})  # a subtree: every name fresh
    doc = parts.document()
    assert node_at(doc, [3])["name"] == "move1" and node_at(doc, [3, 0])["name"] == "b1"
    parts.apply({"op": "duplicate", "path": []})
    assert parts.document()["body"]["type"] == "union" and parts.selection == [1]
    sc.scene_from_dict(parts.document())


def test_duplicate_shared_node(holes):
    holes.apply({"op": "duplicate", "path": [1, 0]})
    doc = holes.document()
    assert len(by_name(doc, "hole")) == 3 and by_name(doc, "hole1")
    holes.apply({"op": "set", "key": "hole1.radius", "value": 0.1})
    assert all(d["radius"] == 0.4 for d in by_name(holes.document(), "hole"))


def test_move_into_union_and_collapse(parts):
    # a into the difference refused (exactly two shapes); wrap d in a union first
    refused(parts, {"op": "move", "path": [0], "parent": [2], "index": 1}, "parent")
    parts.apply({"op": "wrap", "path": [2, 1], "type": "union"})  # cut = c - union(d, sphere1)
    parts.apply({"op": "move", "path": [0], "parent": [2, 1], "index": 0})
    doc = parts.document()
    assert [c.get("name") for c in node_at(doc, [1, 1])["children"]] == ["a", "d", "sphere1"]
    assert parts.selection == [1, 1, 0] and node_at(doc, parts.selection)["name"] == "a"
    # moving one of two children out collapses the boolean
    parts.apply({"op": "move", "path": [0], "parent": [1, 1], "index": 3})
    doc = parts.document()
    assert node_at(doc, [])["name"] == "cut"  # the root union held only move and cut: collapsed
    assert parts.selection == [1, 3] and node_at(doc, parts.selection)["name"] == "move"


def test_move_reorder_and_refusals(parts):
    parts.apply({"op": "move", "path": [2, 1], "parent": [2], "index": 0})  # swap a difference's operands
    assert [c["name"] for c in node_at(parts.document(), [2])["children"]] == ["d", "c"]
    parts.apply({"op": "move", "path": [0], "parent": [], "index": 2})
    assert [c["name"] for c in parts.document()["body"]["children"]] == ["move", "cut", "a"]
    refused(parts, {"op": "move", "path": [], "parent": [], "index": 0}, "path")
    refused(parts, {"op": "move", "path": [1], "parent": [1], "index": 0}, "parent")
    refused(parts, {"op": "move", "path": [0], "parent": [2], "index": 0}, "parent")  # a translate
    refused(parts, {"op": "move", "path": [2], "parent": [], "index": 9}, "index")
    refused(parts, {"op": "move", "path": [2], "parent": [], "index": "0"}, "index")
    refused(parts, {"op": "move", "path": [2], "parent": None, "index": 0}, "parent")


def test_rename_every_occurrence(holes):
    s = holes.structure
    holes.apply({"op": "rename", "path": [1, 0], "name": "bore"})
    doc = holes.document()
    assert not by_name(doc, "hole") and len(by_name(doc, "bore")) == 3
    assert "bore.radius" in holes.values() and "hole.radius" not in holes.values()
    assert holes.structure != s
    holes.apply({"op": "rename", "path": [1, 0], "name": "hole"})
    assert holes.structure == s  # the same structure again
    holes.apply({"op": "rename", "path": [1], "name": "turn"})
    assert node_at(holes.document(), [1])["name"] == "turn" and "turn.angle" in holes.values()


@pytest.mark.parametrize("name", ["", "a.b", 5, None, ["x"], "x" * 10**6, " pad", "tab\there", "cube", "rotate1"])
def test_bad_rename_refused(holes, name):
    refused(holes, {"op": "rename", "path": [0, 0, 0, 0], "name": name}, "name")


def test_set_field(holes):
    s = holes.structure
    assert holes.apply({"op": "set_field", "path": [1], "field": "axis", "value": [0, 0, 1]}) == {"structural": True}
    assert node_at(holes.document(), [1])["axis"] == [0.0, 0.0, 1.0] and holes.structure != s
    holes.apply({"op": "set_field", "path": [0], "field": "k", "value": 0.1})
    assert node_at(holes.document(), [0])["k"] == pytest.approx(0.1) and "difference1.k" in holes.values()
    holes.apply({"op": "set", "key": "difference1.k", "value": 0.2})
    holes.apply({"op": "set_field", "path": [0], "field": "k", "value": 0})
    assert "k" not in node_at(holes.document(), [0]) and "difference1.k" not in holes.values()
    holes.undo()
    assert holes.values()["difference1.k"] == pytest.approx(0.2)
    holes.undo()
    holes.undo()
    holes.undo()
    assert holes.structure == s and holes.document() == EditorModel(holes.path).document()


@pytest.mark.parametrize("op,key", [({"path": [1], "field": "axis", "value": [0, 0, 0]}, "rotate1.axis"),
                                    ({"path": [1], "field": "axis", "value": "x"}, "rotate1.axis"),
                                    ({"path": [1], "field": "axis", "value": [1] * 10**6}, "rotate1.axis"),
                                    ({"path": [1], "field": "axis", "value": [1, None, 0]}, "rotate1.axis"),
                                    ({"path": [1], "field": "angle", "value": 3.0}, "field"),
                                    ({"path": [1], "field": 7, "value": 3.0}, "field"),
                                    ({"path": [0], "field": "k", "value": -0.1}, "difference1.k"),
                                    ({"path": [0], "field": "k", "value": "soft"}, "difference1.k"),
                                    ({"path": [0], "field": "k", "value": True}, "difference1.k"),
                                    ({"path": [0, 0, 0, 0], "field": "radius", "value": 1.0}, "field"),
                                    ({"path": [5], "field": "axis", "value": [1, 0, 0]}, "path")])
def test_bad_set_field_refused(holes, op, key):
    refused(holes, {"op": "set_field", **op}, key)


def test_shared_rotate_field(tmp_path):
    turn = sc.cylinder(0.2, 2.0, name="peg").rotate(90, axis=(1, 0, 0), name="turn")
    m = EditorModel(write_scene(tmp_path, sc.union(turn.translate((1, 0, 0)), turn.translate((-1, 0, 0)))))
    m.apply({"op": "set_field", "path": [1, 0], "field": "axis", "value": [0, 1, 0]})
    occ = by_name(m.document(), "turn")
    assert len(occ) == 2 and all(d["axis"] == [0.0, 1.0, 0.0] for d in occ)


# ---------------------------------------------------------------------------------------------
# Ops, paths, selection: untrusted input
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("op", [None, "set", [], {"op": "nope"}, {"op": 5}, {"op": None}, {}, {"op": "x" * 10**6}])
def test_bad_op_refused(holes, op):
    refused(holes, op, "op")


@pytest.mark.parametrize("path", [[0] * 10**5, [9], [0, 0, 0, 0, 0], [-1], [True], ["0"], [0.0], "0", 0, {"0": 0},
                                  [1, 1]])
def test_bad_path_refused(holes, path):
    refused(holes, {"op": "select", "path": path}, "path")
    refused(holes, {"op": "delete", "path": path}, "path")
    refused(holes, {"op": "rename", "path": path, "name": "x"}, "path")


def test_select_is_not_a_change(holes):
    holes.apply({"op": "select", "path": [1, 0]})
    assert holes.version == 0 and not holes.dirty and not holes.state()["can_undo"]
    assert holes.state()["selection"] == [1, 0] and holes.state()["main"] == "hole.radius"


def test_selection_survives_parameter_edits_and_follows_undo(parts):
    parts.apply({"op": "select", "path": [1, 0]})
    parts.apply({"op": "set", "key": "b.center", "value": [0, 0, 0]})
    assert parts.selection == [1, 0]
    parts.apply({"op": "wrap", "path": [1, 0], "type": "round"})
    assert parts.selection == [1, 0]
    parts.apply({"op": "select", "path": [1, 0, 0]})
    parts.apply({"op": "delete", "path": [0]})
    assert parts.selection is None
    parts.undo()
    assert parts.selection == [1, 0, 0]


# ---------------------------------------------------------------------------------------------
# Undo / redo over mixed sequences
# ---------------------------------------------------------------------------------------------

def test_random_sequence_undo_redo(parts):
    rng = np.random.default_rng(7)
    docs, structures = [parts.document()], [parts.structure]
    for _ in range(40):
        vals = parts.values()
        keys = sorted(k for k in vals if isinstance(vals[k], float) and k.endswith(("radius", "angle", "factor")))
        r = rng.integers(6)
        try:
            if r == 0 and keys:
                parts.apply({"op": "set", "key": keys[rng.integers(len(keys))], "value": float(rng.uniform(0.1, 0.4))})
            elif r == 1:
                parts.apply({"op": "add", "type": ["sphere", "box", "torus"][rng.integers(3)], "parent": None})
            elif r == 2:
                parts.apply({"op": "wrap", "path": [int(rng.integers(len(docs[-1]["body"].get("children", [0]))))]
                             if "children" in docs[-1]["body"] else [], "type": WRAPS[rng.integers(len(WRAPS))]})
            elif r == 3 and "children" in docs[-1]["body"]:
                parts.apply({"op": "delete", "path": [int(rng.integers(len(docs[-1]["body"]["children"])))]})
            elif r == 4:
                parts.apply({"op": "lights", "env": float(rng.uniform(0, 1))})
            else:
                parts.apply({"op": "duplicate", "path": []})
        except EditError:
            assert parts.document() == docs[-1]
            continue
        if parts.document() != docs[-1]:
            docs.append(parts.document())
            structures.append(parts.structure)
    n = len(docs) - 1
    assert n > 20
    for i in range(n, 0, -1):
        assert parts.document() == docs[i] and parts.structure == structures[i]
        assert parts.undo()
    assert parts.document() == docs[0] and not parts.dirty and not parts.undo()
    for i in range(1, n + 1):
        assert parts.redo()
        assert parts.document() == docs[i] and parts.structure == structures[i]
    assert not parts.redo()
    for d in docs:
        sc.scene_from_dict(d)


def test_structure_values(holes):
    s0 = holes.structure
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    holes.apply({"op": "lights", "env": 0.5})
    assert holes.structure == s0
    holes.apply({"op": "add", "type": "sphere", "parent": None})
    s1 = holes.structure
    assert s1 != s0
    holes.apply({"op": "set", "key": "sphere1.radius", "value": 0.5})
    assert holes.structure == s1
    holes.undo()
    holes.undo()
    assert holes.structure == s0
    holes.redo()
    assert holes.structure == s1


def test_new_edit_clears_redo(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    holes.undo()
    assert holes.state()["can_redo"]
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.6})
    assert not holes.state()["can_redo"] and not holes.redo()


def test_dirty_follows_the_saved_point(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    holes.save()
    assert not holes.dirty
    holes.undo()
    assert holes.dirty
    holes.redo()
    assert not holes.dirty


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------

def test_save_writes_the_document(holes):
    holes.apply({"op": "set", "key": "hole.radius", "value": 0.3})
    holes.apply({"op": "add", "type": "torus", "parent": None})
    assert holes.save() == holes.path and not holes.dirty
    again = EditorModel(holes.path)
    assert again.document() == holes.document()
    assert sc.load_scene(holes.path).body.params()["hole.radius"][0] == pytest.approx(0.3)


def test_save_as(holes, tmp_path):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    old = holes.path
    path = holes.save("copy.json")
    assert path == str(tmp_path / "copy.json") and holes.path == path and holes.state()["file"] == "copy.json"
    assert EditorModel(path).values()["ball.radius"] == 0.5
    assert EditorModel(old).values()["ball.radius"] == 1.0
    holes.save("copy.json")  # its own file again: fine


@pytest.mark.parametrize("name", ["../x.json", "a/b.json", "/tmp/abs.json", "..", ".hidden.json", "x.txt", "", "x" * 300
                                  + ".json", "a\\b.json", "nul\0.json", 5, ["a.json"]])
def test_save_as_refused(holes, tmp_path, name):
    before = sorted(os.listdir(tmp_path)), sorted(os.listdir(tmp_path.parent))
    with pytest.raises(EditError) as e:
        holes.save(name)
    assert e.value.key == "name"
    assert (sorted(os.listdir(tmp_path)), sorted(os.listdir(tmp_path.parent))) == before


def test_save_as_refuses_links_out_and_other_files(holes, tmp_path):
    outside = tmp_path.parent / f"{tmp_path.name}-outside"
    outside.mkdir()
    target = outside / "victim.json"
    target.write_text("keep")
    os.symlink(target, tmp_path / "link.json")
    os.symlink(outside / "new.json", tmp_path / "dangling.json")
    with pytest.raises(EditError, match="out of"):
        holes.save("link.json")
    with pytest.raises(EditError, match="out of"):
        holes.save("dangling.json")
    assert target.read_text() == "keep" and not (outside / "new.json").exists()
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(EditError, match="exists"):
        holes.save("other.json")
    assert (tmp_path / "other.json").read_text() == "{}"


def test_save_is_atomic(holes, monkeypatch):
    original = open(holes.path).read()
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})

    def fail(*a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(EditError) as e:
        holes.save()
    assert e.value.key == "name" and "No space" in str(e.value)
    monkeypatch.undo()
    assert open(holes.path).read() == original and holes.dirty
    assert not [f for f in os.listdir(holes.folder) if "sdfcsg" in f]  # no temporary file left


def test_autosave_and_recovery(holes, tmp_path):
    assert holes.autosave() is None  # nothing unsaved
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    holes.apply({"op": "add", "type": "box", "parent": None})
    side = holes.autosave()
    assert side == holes.sidecar_path == str(tmp_path / ".holes.json.autosave.json") and os.path.exists(side)
    assert holes.autosave() is None  # unchanged since
    edited = holes.document()
    assert sc.scene_to_dict(sc.load_scene(side))["body"]["children"][1]["name"] == "box1"
    # "crash": a new model of the same file offers the sidecar
    again = EditorModel(holes.path)
    rec = again.recovery()
    assert rec["sidecar"] == ".holes.json.autosave.json" and "T" in rec["saved"]
    assert again.state()["recovery"] == rec
    assert again.apply({"op": "restore"}) == {"structural": True}
    assert again.document() == edited and again.dirty and again.recovery() is None
    again.undo()
    assert again.values()["ball.radius"] == 1.0 and "box1.size" not in again.values()
    # a save removes the sidecar
    holes.save()
    assert not os.path.exists(side) and EditorModel(holes.path).recovery() is None


def test_discard_recovery(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    side = holes.autosave()
    again = EditorModel(holes.path)
    assert again.recovery() is not None
    v = again.version
    again.apply({"op": "discard_recovery"})
    assert again.recovery() is None and not os.path.exists(side) and again.version == v
    refused(again, {"op": "restore"}, "op")


def test_clean_undo_removes_own_sidecar(holes):
    holes.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    side = holes.autosave()
    holes.undo()
    assert holes.autosave() is None and not os.path.exists(side)


def test_unusable_sidecars_are_ignored(holes, tmp_path):
    side = holes.sidecar_path
    with open(side, "w") as f:
        f.write("{not json")
    assert EditorModel(holes.path).recovery() is None
    with open(side, "w") as f:
        f.write(open(holes.path).read())  # the same as the file: nothing to recover
    assert EditorModel(holes.path).recovery() is None
    os.unlink(side)
    outside = tmp_path.parent / f"{tmp_path.name}-elsewhere.json"
    outside.write_text(json.dumps(holes.document()).replace('"ball"', '"orb"'))
    os.symlink(outside, side)
    m = EditorModel(holes.path)
    assert m.recovery() is None
    m.apply({"op": "set", "key": "ball.radius", "value": 0.5})
    assert m.autosave() is None and "ball" not in outside.read_text()  # never written through a link


def test_recovery_of_a_scene_never_saved(tmp_path):
    p = str(tmp_path / "draft.json")
    m = EditorModel(p)
    m.apply({"op": "add", "type": "cone", "parent": None})
    assert m.autosave() == str(tmp_path / ".draft.json.autosave.json")
    again = EditorModel(p)
    assert again.recovery() is not None
    again.apply({"op": "restore"})
    assert again.document() == m.document()
    again.save()
    assert os.path.exists(p) and not os.path.exists(m.sidecar_path)


def test_sidecar_names_no_path_without_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = EditorModel()
    m.apply({"op": "set", "key": "sphere.radius", "value": 0.5})
    assert m.autosave() is None and os.listdir(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# Scale: deep trees
# ---------------------------------------------------------------------------------------------

def test_deep_tree(tmp_path):
    # deeper than Python's default recursion limit: every walk runs under nodes.deep_tree
    node = sc.sphere(0.5, name="core")
    for _ in range(1200):
        node = node.translate((0.001, 0, 0))
    m = EditorModel(write_scene(tmp_path, node))
    path = [0] * 1200
    m.apply({"op": "select", "path": path})
    assert m.state()["main"] == "core.radius"
    m.apply({"op": "set", "key": "core.radius", "value": 0.25})
    m.apply({"op": "wrap", "path": path, "type": "round"})
    assert node_at(m.document(), path)["type"] == "round"
    m.undo()
    m.undo()
    assert m.values()["core.radius"] == 0.5
    assert math.isclose(m.values()["translate1199.offset"][0], 0.001)
    m.apply({"op": "set", "key": "core.radius", "value": 0.2})
    assert m.autosave() and EditorModel(m.path).recovery() is not None
    text = m.state_json(type="state")
    with sc.program.nodes.deep_tree():
        assert json.loads(text)["type"] == "state"
    m.save()


def test_undo_refused_when_a_referenced_file_went_away(tmp_path):
    (tmp_path / "m.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    floor = {"type": "ply", "filename": str(tmp_path / "m.ply")}
    p = write_scene(tmp_path, sc.sphere(name="s"), extra_shapes={"floor": floor})
    m = EditorModel(p)
    assert m.document()["shapes"]["floor"]["filename"] == "m.ply"
    m.apply({"op": "add", "type": "box", "parent": None})
    os.rename(tmp_path / "m.ply", tmp_path / "gone.ply")
    before = snapshot(m)
    with pytest.raises(EditError, match="m.ply"):
        m.undo()
    assert snapshot(m) == before and m.state()["can_undo"]
    os.rename(tmp_path / "gone.ply", tmp_path / "m.ply")
    assert m.undo() and m.document()["body"]["type"] == "sphere"


def test_every_primitive_and_wrapper_has_sane_panel_entries(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = EditorModel()
    catalogue = m.state()["catalogue"]
    for kind in catalogue["primitives"]:
        m.apply({"op": "select", "path": None})
        m.apply({"op": "add", "type": kind, "parent": None})
        st = m.state()
        keys = [p["key"] for p in st["params"]]
        assert st["main"] in keys and f"{kind}1.center" in keys and f"{kind}1.albedo" in keys
    for kind in catalogue["booleans"] + catalogue["transforms"] + catalogue["modifiers"]:
        m.apply({"op": "wrap", "path": [1], "type": kind, "k": 0.05})
        st = m.state()
        assert st["tree"]["children"][1]["type"] == kind and m.selection == [1]
        assert st["main"] is None or st["main"] in [p["key"] for p in st["params"]]
    for key, value in m.values().items():
        prefix = key.rpartition(".")[0]
        path = next(t["path"] for t in _items(m.state()["tree"]) if t["key"] == prefix)
        m.apply({"op": "select", "path": path})
        entry = next(p for p in m.state()["params"] if p["key"] == key)
        assert entry["value"] == value
        if entry["kind"] == "scalar":
            assert entry["min"] <= value <= entry["max"] and entry["step"] > 0
            rules = sc.REGISTRY[next(t["type"] for t in _items(m.state()["tree"]) if t["key"] == prefix)] \
                .constraints.get(entry["name"], {})
            if rules.get("positive"):
                assert entry["min"] > 0
            if rules.get("nonnegative"):
                assert entry["min"] >= 0
    sc.scene_from_dict(m.document())


def _items(tree):
    yield tree
    for c in tree["children"]:
        yield from _items(c)


def test_edit_error_is_a_value_error():
    e = EditError("ball.radius: must be > 0, got -1.0", "ball.radius")
    assert isinstance(e, ValueError) and e.key == "ball.radius" and str(e).startswith("ball.radius")
    assert EditError("x").key is None
