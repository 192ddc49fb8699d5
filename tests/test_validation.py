"""Bad input is refused with a clear error: constructor arguments name the parameter, scene files
name the JSON path of the offending value."""

import copy
import json
import math

import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.backend import Array3f, Float
from sdfcsg.scene import SceneError

NAN, INF = math.nan, math.inf


def _ball():
    return sc.sphere(0.5)


# (id, call, exception type, parameter name that must appear in the message)
BAD_ARGS = [
    ("sphere-negative-radius", lambda: sc.sphere(-1.0), ValueError, "radius"),
    ("sphere-zero-radius", lambda: sc.sphere(0.0), ValueError, "radius"),
    ("sphere-nan-radius", lambda: sc.sphere(NAN), ValueError, "radius"),
    ("sphere-inf-radius", lambda: sc.sphere(INF), ValueError, "radius"),
    ("sphere-float32-overflow-radius", lambda: sc.sphere(1e39), ValueError, "radius"),
    ("sphere-none-radius", lambda: sc.sphere(None), TypeError, "radius"),
    ("sphere-string-radius", lambda: sc.sphere("1"), TypeError, "radius"),
    ("sphere-bool-radius", lambda: sc.sphere(True), TypeError, "radius"),
    ("sphere-list-radius", lambda: sc.sphere([1.0]), TypeError, "radius"),
    ("sphere-none-radius", lambda: sc.sphere(None), TypeError, "radius"),
    ("sphere-short-center", lambda: sc.sphere(1.0, center=(0, 0)), ValueError, "center"),
    ("sphere-long-center", lambda: sc.sphere(1.0, center=(0, 0, 0, 0)), ValueError, "center"),
    ("sphere-number-center", lambda: sc.sphere(1.0, center=0.0), TypeError, "center"),
    ("sphere-string-center", lambda: sc.sphere(1.0, center="abc"), TypeError, "center"),
    ("sphere-nan-center", lambda: sc.sphere(1.0, center=(0, NAN, 0)), ValueError, "center[1]"),
    ("sphere-bool-center", lambda: sc.sphere(1.0, center=(0, True, 0)), TypeError, "center[1]"),
    ("albedo-above-one", lambda: sc.sphere(1.0, albedo=(1.2, 0.5, 0.5)), ValueError, "albedo"),
    ("albedo-negative", lambda: sc.box(1.0, albedo=(0.5, -0.1, 0.5)), ValueError, "albedo"),
    ("albedo-scalar-negative", lambda: sc.cylinder(albedo=-0.5), ValueError, "albedo"),
    ("albedo-short", lambda: sc.torus(albedo=(0.5, 0.5)), ValueError, "albedo"),
    ("box-negative-size", lambda: sc.box(-1.0), ValueError, "size"),
    ("box-zero-size-component", lambda: sc.box((1, 0, 1)), ValueError, "size"),
    ("box-short-size", lambda: sc.box((1, 1)), ValueError, "size"),
    ("box-string-size", lambda: sc.box("big"), TypeError, "size"),
    ("rounded-box-radius-too-big", lambda: sc.rounded_box((1, 2, 2), radius=0.5), ValueError, "radius"),
    ("rounded-box-negative-radius", lambda: sc.rounded_box(1.0, radius=-0.1), ValueError, "radius"),
    ("rounded-box-zero-size", lambda: sc.rounded_box((1, 1, 0), radius=0.1), ValueError, "size"),
    ("cylinder-zero-radius", lambda: sc.cylinder(0.0, 1.0), ValueError, "radius"),
    ("cylinder-negative-height", lambda: sc.cylinder(0.5, -1.0), ValueError, "height"),
    ("cylinder-inf-height", lambda: sc.cylinder(0.5, INF), ValueError, "height"),
    ("capsule-short-a", lambda: sc.capsule(a=(0, 0)), ValueError, "a"),
    ("capsule-nan-b", lambda: sc.capsule(b=(0, 0, NAN)), ValueError, "b[2]"),
    ("capsule-zero-radius", lambda: sc.capsule(radius=0.0), ValueError, "radius"),
    ("torus-minor-equals-major", lambda: sc.torus(1.0, 1.0), ValueError, "minor_radius"),
    ("torus-minor-above-major", lambda: sc.torus(0.5, 0.8), ValueError, "minor_radius"),
    ("torus-zero-major", lambda: sc.torus(0.0, 0.1), ValueError, "major_radius"),
    ("cone-zero-radius", lambda: sc.cone(0.0), ValueError, "radius"),
    ("cone-negative-top", lambda: sc.cone(0.5, 1.0, top_radius=-0.1), ValueError, "top_radius"),
    ("cone-nan-height", lambda: sc.cone(0.5, NAN), ValueError, "height"),
    ("ellipsoid-zero-radius", lambda: sc.ellipsoid((1, 0, 1)), ValueError, "radii"),
    ("ellipsoid-scalar", lambda: sc.ellipsoid(1.0), TypeError, "radii"),
    ("plane-zero-normal", lambda: sc.plane((0, 0, 0)), ValueError, "normal"),
    ("plane-inf-offset", lambda: sc.plane(offset=INF), ValueError, "offset"),
    ("plane-string-offset", lambda: sc.plane(offset="1"), TypeError, "offset"),
    ("primitive-unknown-kwarg", lambda: sc.Sphere(radius=1.0, radiuss=2.0), TypeError, "radiuss"),
    ("function-unknown-kwarg", lambda: sc.sphere(1.0, colour=(1, 0, 0)), TypeError, "colour"),
    ("bad-name-dot", lambda: sc.sphere(1.0, name="a.b"), ValueError, "name"),
    ("bad-name-empty", lambda: sc.box(name=""), ValueError, "name"),
    ("bad-name-number", lambda: sc.box(name=3), ValueError, "name"),
    ("union-negative-k", lambda: sc.union(_ball(), _ball(), k=-0.1), ValueError, "k"),
    ("union-nan-k", lambda: sc.union(_ball(), _ball(), k=NAN), ValueError, "k"),
    ("union-string-k", lambda: sc.union(_ball(), _ball(), k="0.1"), TypeError, "k"),
    ("union-one-shape", lambda: sc.union(_ball()), ValueError, "shapes"),
    ("union-not-a-node", lambda: sc.union(_ball(), "ball"), TypeError, "children[1]"),
    ("intersection-inf-k", lambda: sc.intersection(_ball(), _ball(), k=INF), ValueError, "k"),
    ("difference-negative-k", lambda: sc.difference(_ball(), _ball(), k=-1.0), ValueError, "k"),
    ("difference-bool-k", lambda: sc.difference(_ball(), _ball(), k=True), TypeError, "k"),
    ("union-unknown-kwarg", lambda: sc.Union(_ball(), _ball(), kk=0.1), TypeError, "kk"),
    ("round-negative-radius", lambda: _ball().round(-0.1), ValueError, "radius"),
    ("round-string-radius", lambda: _ball().round("0.1"), TypeError, "radius"),
    ("shell-zero-thickness", lambda: _ball().shell(0.0), ValueError, "thickness"),
    ("shell-nan-thickness", lambda: _ball().shell(NAN), ValueError, "thickness"),
    ("translate-short-offset", lambda: _ball().translate((1, 2)), ValueError, "offset"),
    ("translate-none-offset", lambda: _ball().translate(None), TypeError, "offset"),
    ("translate-inf-offset", lambda: _ball().translate((0, INF, 0)), ValueError, "offset[1]"),
    ("translate-unknown-kwarg", lambda: sc.Translate(_ball(), (0, 0, 1), shift=1), TypeError, "shift"),
    ("rotate-nan-angle", lambda: _ball().rotate(NAN), ValueError, "angle"),
    ("rotate-list-angle", lambda: _ball().rotate([90.0]), TypeError, "angle"),
    ("rotate-zero-axis", lambda: _ball().rotate(30, axis=(0, 0, 0)), ValueError, "axis"),
    ("rotate-short-axis", lambda: _ball().rotate(30, axis=(1, 0)), ValueError, "axis"),
    ("scale-zero-factor", lambda: _ball().scale(0.0), ValueError, "factor"),
    ("scale-negative-factor", lambda: _ball().scale(-2.0), ValueError, "factor"),
    ("scale-vector-factor", lambda: _ball().scale((1, 2, 3)), TypeError, "factor"),
    ("mirror-zero-axis", lambda: _ball().mirror((0, 0, 0)), ValueError, "axis"),
    ("mirror-bool-axis", lambda: _ball().mirror((True, 0, 0)), TypeError, "axis[0]"),
    ("camera-fov-zero", lambda: sc.Camera(fov=0.0), ValueError, "fov"),
    ("camera-fov-180", lambda: sc.Camera(fov=180.0), ValueError, "fov"),
    ("camera-fov-negative", lambda: sc.Camera(fov=-10.0), ValueError, "fov"),
    ("camera-fov-nan", lambda: sc.Camera(fov=NAN), ValueError, "fov"),
    ("camera-fov-string", lambda: sc.Camera(fov="40"), TypeError, "fov"),
    ("camera-up-parallel", lambda: sc.Camera(origin=(0, 0, 5), target=(0, 0, 0), up=(0, 0, 1)), ValueError, "up"),
    ("camera-up-zero", lambda: sc.Camera(up=(0, 0, 0)), ValueError, "up"),
    ("camera-target-is-origin", lambda: sc.Camera(origin=(1, 1, 1), target=(1, 1, 1)), ValueError, "target"),
    ("camera-short-origin", lambda: sc.Camera(origin=(1, 1)), ValueError, "origin"),
    ("segments-too-few", lambda: _ball().to_manifold(segments=2), ValueError, "segments"),
    ("set-params-negative", lambda: sc.sphere(1.0, name="ball").set_params({"ball.radius": -1.0}),
     ValueError, "ball.radius"),
    ("set-params-unknown-key", lambda: sc.sphere(1.0, name="ball").set_params({"ball.radiu": 1.0}),
     KeyError, "ball.radiu"),
    # float32 cannot hold it (stored as 0 or a subnormal), or its squares overflow in float32.
    ("sphere-subnormal-radius", lambda: sc.sphere(1e-46), ValueError, "radius"),
    ("sphere-radius-below-min-length", lambda: sc.sphere(1e-30), ValueError, "radius"),
    ("sphere-radius-above-max-length", lambda: sc.sphere(1e30), ValueError, "radius"),
    ("sphere-huge-integer-radius", lambda: sc.sphere(10 ** 400), ValueError, "radius"),
    ("sphere-huge-integer-center", lambda: sc.sphere(1.0, center=(0, 10 ** 400, 0)), ValueError, "center[1]"),
    ("sphere-far-center", lambda: sc.sphere(1.0, center=(0, 0, 3e38)), ValueError, "center"),
    ("sphere-wide-drjit-center", lambda: sc.sphere(1.0, center=Array3f([0, 1], [0, 1], [0, 1])), ValueError,
     "center"),
    ("box-subnormal-size", lambda: sc.box((1, 1e-45, 1)), ValueError, "size"),
    ("capsule-far-b", lambda: sc.capsule(b=(0, 0, 1e20)), ValueError, "b"),
    ("plane-far-offset", lambda: sc.plane(offset=1e30), ValueError, "offset"),
    ("union-subnormal-k", lambda: sc.union(_ball(), _ball(), k=1e-46), ValueError, "k"),
    ("union-k-below-min-length", lambda: sc.union(_ball(), _ball(), k=1e-20), ValueError, "k"),
    ("round-far-radius", lambda: _ball().round(1e30), ValueError, "radius"),
    ("shell-tiny-thickness", lambda: _ball().shell(1e-30), ValueError, "thickness"),
    ("translate-far-offset", lambda: _ball().translate((1e30, 0, 0)), ValueError, "offset"),
    ("scale-tiny-factor", lambda: sc.sphere(1e18).scale(1e-30), ValueError, "factor"),
    ("scale-beyond-max-length", lambda: sc.sphere(1e17).scale(100.0), ValueError, "factor"),
    ("rotate-huge-integer-angle", lambda: _ball().rotate(10 ** 400), ValueError, "angle"),
    ("difference-three-shapes", lambda: sc.Difference(_ball(), _ball(), _ball()), TypeError, "two shapes"),
    ("difference-function-three-shapes", lambda: sc.difference(_ball(), _ball(), _ball()), TypeError,
     "two shapes"),
    ("set-params-list", lambda: sc.sphere(1.0, name="ball").set_params([("ball.radius", 1.0)]), TypeError,
     "values"),
    ("scene-body-not-node", lambda: sc.Scene(body="ball"), TypeError, "body"),
    ("scene-camera-dict", lambda: sc.Scene(_ball(), camera={"fov": 40}), TypeError, "camera"),
    ("scene-light-type", lambda: sc.Scene(_ball(), lights=[{"type": "sun"}]), SceneError, "lights[0].type"),
    ("scene-light-negative", lambda: sc.Scene(_ball(), lights=[{"type": "point", "intensity": -1.0}]),
     SceneError, "lights[0].intensity"),
    ("scene-background-negative", lambda: sc.Scene(_ball(), background=(0.1, -0.1, 0.1)), SceneError,
     "background"),
    ("scene-shape-no-type", lambda: sc.Scene(_ball(), extra_shapes={"floor": {"size": 1}}), SceneError,
     "extra_shapes.floor.type"),
]


@pytest.mark.parametrize("call, exc, param", [c[1:] for c in BAD_ARGS], ids=[c[0] for c in BAD_ARGS])
def test_bad_constructor_argument(call, exc, param):
    with pytest.raises(exc) as info:
        call()
    assert param in str(info.value)


# ---------------------------------------------------------------------------------------------
# Bad scene files
# ---------------------------------------------------------------------------------------------

GOOD = {
    "format": "sdfcsg-scene",
    "version": 1,
    "body": {
        "type": "difference",
        "children": [
            {"type": "sphere", "name": "ball", "radius": 1.0, "center": [0, 0, 0], "albedo": [0.8, 0.2, 0.2]},
            {"type": "rotate", "angle": 90.0, "axis": [1, 0, 0],
             "child": {"type": "union", "k": 0.1, "children": [
                 {"type": "cylinder", "radius": 0.3, "height": 3.0},
                 {"type": "torus", "major_radius": 0.8, "minor_radius": 0.1}]}},
        ],
    },
    "camera": {"origin": [4, 3, 2], "target": [0, 0, 0], "up": [0, 0, 1], "fov": 40},
    "lights": [{"type": "directional", "irradiance": [1, 1, 1], "direction": [0, 0, -1]},
               {"type": "point", "intensity": 5.0, "position": [2, 2, 2]}],
    "background": [0.1, 0.1, 0.1],
    "shapes": {"floor": {"type": "rectangle"}},
}


def _set(path, value):
    """A mutation setting ``doc[path...] = value`` (path as a tuple of keys/indices)."""
    def apply(doc):
        target = doc
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value
    return apply


def _delete(path):
    def apply(doc):
        target = doc
        for k in path[:-1]:
            target = target[k]
        del target[path[-1]]
    return apply


B0 = ("body", "children", 0)                       # the sphere
U = ("body", "children", 1, "child")               # the smooth union
CYL = U + ("children", 0)

# (id, mutation of GOOD (a function) or raw text, expected JSON path)
BAD_FILES = [
    ("unknown-node-type", _set(CYL + ("type",), "cylindre"), "body.children[1].child.children[0].type"),
    ("missing-node-type", _delete(B0 + ("type",)), "body.children[0].type"),
    ("node-type-not-string", _set(B0 + ("type",), 3), "body.children[0].type"),
    ("node-not-object", _set(B0, [1, 2, 3]), "body.children[0]"),
    ("string-radius", _set(B0 + ("radius",), "1.0"), "body.children[0].radius"),
    ("list-radius", _set(B0 + ("radius",), [1.0]), "body.children[0].radius"),
    ("bool-radius", _set(B0 + ("radius",), True), "body.children[0].radius"),
    ("null-radius", _set(B0 + ("radius",), None), "body.children[0].radius"),
    ("negative-radius", _set(CYL + ("radius",), -0.3), "body.children[1].child.children[0].radius"),
    ("zero-radius", _set(B0 + ("radius",), 0), "body.children[0].radius"),
    ("unknown-field", _set(B0 + ("radiuss",), 1.0), "body.children[0].radiuss"),
    ("unknown-field-on-op", _set(U + ("blend",), 0.1), "body.children[1].child.blend"),
    ("children-on-primitive", _set(B0 + ("children",), []), "body.children[0].children"),
    ("short-center", _set(B0 + ("center",), [0, 0]), "body.children[0].center"),
    ("long-axis", _set(("body", "children", 1, "axis"), [1, 0, 0, 0]), "body.children[1].axis"),
    ("string-in-vector", _set(B0 + ("center",), [0, "1", 0]), "body.children[0].center[1]"),
    ("number-for-vector", _set(B0 + ("center",), 0.0), "body.children[0].center"),
    ("albedo-out-of-range", _set(B0 + ("albedo",), [0.8, 1.5, 0.2]), "body.children[0].albedo"),
    ("torus-minor-ge-major", _set(U + ("children", 1, "minor_radius"), 0.9),
     "body.children[1].child.children[1].minor_radius"),
    ("zero-axis", _set(("body", "children", 1, "axis"), [0, 0, 0]), "body.children[1].axis"),
    ("negative-k", _set(U + ("k",), -0.1), "body.children[1].child.k"),
    ("missing-child", _delete(("body", "children", 1, "child")), "body.children[1].child"),
    ("missing-required-field", _delete(("body", "children", 1, "angle")), "body.children[1].angle"),
    ("missing-children", _delete(U + ("children",)), "body.children[1].child.children"),
    ("children-not-list", _set(U + ("children",), {"type": "sphere"}), "body.children[1].child.children"),
    ("difference-three-children", lambda d: d["body"]["children"].append({"type": "box"}), "body.children"),
    ("union-one-child", _set(U + ("children",), [{"type": "box"}]), "body.children[1].child"),
    ("name-with-dot", _set(B0 + ("name",), "a.b"), "body.children[0].name"),
    ("name-not-string", _set(B0 + ("name",), ["ball"]), "body.children[0].name"),
    ("id-not-string", _set(CYL + ("id",), 7), "body.children[1].child.children[0].id"),
    ("float32-overflow", _set(B0 + ("radius",), 1e39), "body.children[0].radius"),
    ("float32-subnormal", _set(B0 + ("radius",), 1e-40), "body.children[0].radius"),
    ("float32-subnormal-size", _set(CYL + ("height",), 1e-45), "body.children[1].child.children[0].height"),
    ("radius-below-min-length", _set(B0 + ("radius",), 1e-30), "body.children[0].radius"),
    ("k-float32-zero", _set(U + ("k",), 1e-46), "body.children[1].child.k"),
    ("huge-integer", _set(B0 + ("radius",), 10 ** 400), "body.children[0].radius"),
    ("bad-version", _set(("version",), 2), "version"),
    ("string-version", _set(("version",), "1"), "version"),
    ("missing-version", _delete(("version",)), "version"),
    ("wrong-format", _set(("format",), "mitsuba"), "format"),
    ("missing-format", _delete(("format",)), "format"),
    ("unknown-top-field", _set(("materials",), {}), "materials"),
    ("missing-body", _delete(("body",)), "body"),
    ("camera-bad-fov", _set(("camera", "fov"), 200), "camera.fov"),
    ("camera-up-parallel", _set(("camera", "up"), [4, 3, 2]), "camera.up"),
    ("camera-unknown-field", _set(("camera", "zoom"), 2), "camera.zoom"),
    ("camera-not-object", _set(("camera",), [0, 0, 0]), "camera"),
    ("lights-not-list", _set(("lights",), {"type": "point"}), "lights"),
    ("light-not-object", _set(("lights", 1), "sun"), "lights[1]"),
    ("light-unknown-type", _set(("lights", 1, "type"), "sun"), "lights[1].type"),
    ("light-missing-type", _delete(("lights", 0, "type")), "lights[0].type"),
    ("light-negative-irradiance", _set(("lights", 0, "irradiance"), [1, -1, 1]), "lights[0].irradiance"),
    ("light-string-intensity", _set(("lights", 1, "intensity"), "bright"), "lights[1].intensity"),
    ("light-zero-direction", _set(("lights", 0, "direction"), [0, 0, 0]), "lights[0].direction"),
    ("light-short-position", _set(("lights", 1, "position"), [1, 2]), "lights[1].position"),
    ("light-unknown-field", _set(("lights", 1, "radius"), 1.0), "lights[1].radius"),
    ("light-bad-rgb-object", _set(("lights", 0, "irradiance"), {"type": "srgb", "value": [1, 1, 1]}),
     "lights[0].irradiance.type"),
    ("light-rgb-object-negative", _set(("lights", 0, "irradiance"), {"type": "rgb", "value": [1, -1, 1]}),
     "lights[0].irradiance.value"),
    ("spot-cutoff-zero", _set(("lights", 1), {"type": "spot", "cutoff_angle": 0.0}), "lights[1].cutoff_angle"),
    ("spot-beam-too-wide", _set(("lights", 1), {"type": "spot", "beam_width": 200}), "lights[1].beam_width"),
    ("light-to-world-not-transform", _set(("lights", 1, "to_world"), "up"), "lights[1].to_world"),
    ("light-to-world-unknown-key", _set(("lights", 1, "to_world"), {"shear": 1}), "lights[1].to_world.shear"),
    ("light-to-world-zero-axis", _set(("lights", 1, "to_world"), {"rotate": {"axis": [0, 0, 0], "angle": 9}}),
     "lights[1].to_world.rotate.axis"),
    ("shape-to-world-3-rows", _set(("shapes", "floor", "to_world"), [[1, 0, 0, 0]] * 3), "shapes.floor.to_world"),
    ("shape-to-world-short-row", _set(("shapes", "floor", "to_world"), [[1, 0, 0, 0]] * 3 + [[0, 1]]),
     "shapes.floor.to_world[3]"),
    ("shape-to-world-zero-scale", _set(("shapes", "floor", "to_world"), {"scale": [1, 0, 1]}),
     "shapes.floor.to_world.scale"),
    ("shape-to-world-string-translate", _set(("shapes", "floor", "to_world"), {"translate": [0, "x", 0]}),
     "shapes.floor.to_world.translate[1]"),
    ("background-negative", _set(("background",), [0.1, -0.1, 0.1]), "background"),
    ("background-short", _set(("background",), [0.1, 0.1]), "background"),
    ("shapes-not-object", _set(("shapes",), [{"type": "rectangle"}]), "shapes"),
    ("shape-missing-type", _delete(("shapes", "floor", "type")), "shapes.floor.type"),
    ("shape-not-object", _set(("shapes", "floor"), "rectangle"), "shapes.floor"),
    ("nan-token", '{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": NaN}}',
     "body.radius"),
    ("infinity-token",
     '{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "center": [0, -Infinity, 0]}}',
     "body.center[1]"),
    ("overflowing-literal",
     '{"format": "sdfcsg-scene", "version": 1, "body": {"type": "box", "size": [1, 1, 1e400]}}',
     "body.size[2]"),
    ("duplicate-key",
     '{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": 1, "radius": 2}}',
     "body.radius"),
]


def _write(tmp_path, bad):
    if isinstance(bad, str):
        text = bad
    else:
        doc = copy.deepcopy(GOOD)
        bad(doc)
        text = json.dumps(doc)
    path = tmp_path / "bad.json"
    path.write_text(text)
    return path


def test_good_file_loads(tmp_path):
    path = tmp_path / "good.json"
    path.write_text(json.dumps(GOOD))
    scene = sc.load_scene(path)
    assert isinstance(scene.body, sc.Difference)
    assert scene.camera == sc.Camera(origin=(4, 3, 2))


@pytest.mark.parametrize("bad, expected", [c[1:] for c in BAD_FILES], ids=[c[0] for c in BAD_FILES])
def test_bad_scene_file(tmp_path, bad, expected):
    path = _write(tmp_path, bad)
    with pytest.raises(SceneError) as info:
        sc.load_scene(path)
    msg = str(info.value)
    assert info.value.path == expected
    assert msg.startswith(f"{path}: {expected}: "), msg
    assert len(msg) > len(f"{path}: {expected}: ") + 5  # says what was expected


def test_unknown_type_lists_known_types(tmp_path):
    with pytest.raises(SceneError) as info:
        sc.load_scene(_write(tmp_path, _set(CYL + ("type",), "cylindre")))
    for name in sc.REGISTRY:
        assert name in str(info.value)


def test_same_name_different_node_names_both_paths(tmp_path):
    other = {"type": "sphere", "name": "ball", "radius": 2.0}
    path = _write(tmp_path, _set(CYL, other))
    with pytest.raises(SceneError) as info:
        sc.load_scene(path)
    msg = str(info.value)
    assert "body.children[0]" in msg and "body.children[1].child.children[0]" in msg and "'ball'" in msg


def test_name_reused_inside_its_own_subtree(tmp_path):
    inner = {"type": "sphere", "name": "ring", "radius": 0.2}
    path = _write(tmp_path, _set(U + ("name",), "ring"))
    doc = json.loads(path.read_text())
    doc["body"]["children"][1]["child"]["children"][0] = inner
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError) as info:
        sc.load_scene(path)
    assert info.value.path == "body.children[1].child"
    assert "body.children[1].child.children[0]" in str(info.value)


@pytest.mark.parametrize("text, line", [
    ('{"format": "sdfcsg-scene",\n "version": 1,\n "body": {"type": "sphere",}\n}', 3),
    ('{"format": "sdfcsg-scene", "version": 1}\n}', 2),
    ("", 1),
    ("format: sdfcsg-scene\nversion: 1\n", 1),
])
def test_not_json_names_file_and_line(tmp_path, text, line):
    path = tmp_path / "broken.json"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        sc.load_scene(path)
    assert str(info.value).startswith(f"{path}:{line}:")
    assert f"line {line}" in str(info.value)


def test_binary_file(tmp_path):
    path = tmp_path / "image.json"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(SceneError, match="UTF-8"):
        sc.load_scene(path)


def test_unreadable_paths(tmp_path):
    with pytest.raises(FileNotFoundError):
        sc.load_scene(tmp_path / "missing.json")
    with pytest.raises(SceneError, match="cannot read"):
        sc.load_scene(tmp_path)


def test_top_level_not_an_object(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[1, 2, 3]")
    with pytest.raises(SceneError, match="JSON object"):
        sc.load_scene(path)


def test_scene_from_dict_rejects_python_nan():
    doc = copy.deepcopy(GOOD)
    doc["lights"][1]["position"] = [0.0, np.nan, 0.0]
    with pytest.raises(SceneError) as info:
        sc.scene_from_dict(doc)
    assert info.value.path == "lights[1].position[1]"


def test_save_refuses_non_finite_and_non_json(tmp_path):
    # Constructors refuse float32 overflow; a parameter can still turn infinite in place (e.g. a
    # diverging optimizer writing into the live variable), and saving must refuse it.
    huge = sc.sphere(1.0)
    radius = huge.params()["sphere0.radius"]
    radius += Float(math.inf)  # (in place: the node's own variable)
    with pytest.raises(SceneError) as info:
        sc.save_scene(huge, tmp_path / "huge.json")
    assert info.value.path == "body.radius"
    import mitsuba as mi

    # A Mitsuba transform (as the README's Mitsuba snippet builds one) is written as its matrix.
    T = mi.ScalarTransform4f().translate([0, 0, -1]).scale(5)
    scene = sc.Scene(sc.sphere(1.0), extra_shapes={"floor": {"type": "rectangle", "to_world": T}})
    with pytest.raises(TypeError, match="scene"):
        sc.save_scene("ball", tmp_path / "str.json")
    assert not list(tmp_path.iterdir())
    sc.save_scene(scene, tmp_path / "obj.json")
    back = sc.load_scene(tmp_path / "obj.json").extra_shapes["floor"]["to_world"]
    np.testing.assert_array_equal(back, np.array(T.matrix))


def test_cli_reports_scene_errors(tmp_path, capsys):
    from sdfcsg import cli

    path = _write(tmp_path, _set(CYL + ("radius",), -0.3))
    rc = cli.main(["mesh", str(path), "-o", str(tmp_path / "out.stl")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "body.children[1].child.children[0].radius" in err and "Traceback" not in err
    assert not (tmp_path / "out.stl").exists()
