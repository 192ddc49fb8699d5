"""Scene files: exact round trips (dicts and SDF values bit for bit), shared nodes, atomic saves."""

# Private: scene._number/_F32 (float32 text over every float32; node constructors accept only a bounded range).

import json
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sdfcsg as sc
from sdfcsg import scene as scene_mod
from sdfcsg.program.primitives import Primitive


def _shared_named():
    bore = sc.cylinder(0.25, 3.0, name="bore")
    return sc.box(1.5) - bore - bore.rotate(90, (1, 0, 0)) - bore.rotate(90, (0, 1, 0))


def _shared_unnamed():
    c = sc.cylinder(0.3, 3.0)
    return (sc.sphere(1.0) - c) - c.rotate(77.0, (0.3, 0.4, 0.5))


#: Named example trees; together they use every registered node type (checked below).
EXAMPLES = {
    "sphere": lambda: sc.sphere(0.7, center=(0.1, -0.2, 0.3), albedo=(0.9, 0.1, 0.2), name="ball"),
    "box": lambda: sc.box((1.0, 0.6, 0.4), center=(0.05, 0, 0)),
    "box-scalar-size": lambda: sc.box(0.9, albedo=0.3),
    "rounded_box": lambda: sc.rounded_box((1.0, 0.8, 0.6), radius=0.13),
    "cylinder": lambda: sc.cylinder(0.33, 1.7, center=(0, 0.1, 0)),
    "capsule": lambda: sc.capsule((0.1, 0.2, -0.4), (-0.1, 0, 0.45), radius=0.21),
    "torus": lambda: sc.torus(0.77, 0.19),
    "cone": lambda: sc.cone(0.6, 1.3, top_radius=0.1),
    "cone-pointed": lambda: sc.cone(0.6, 1.3),
    "ellipsoid": lambda: sc.ellipsoid((0.9, 0.45, 0.3)),
    "plane": lambda: sc.plane((0.2, 0.3, 1.0), offset=0.11) & sc.sphere(1.0),
    "union": lambda: sc.sphere(0.5) | sc.box(0.7, center=(0.4, 0, 0)),
    "union-3": lambda: sc.union(sc.sphere(0.4), sc.box(0.5), sc.torus(0.6, 0.1), name="u"),
    "intersection": lambda: sc.sphere(0.8) & sc.box(1.2),
    "difference": lambda: sc.box(1.0) - sc.sphere(0.6),
    "smooth-union": lambda: sc.union(sc.sphere(0.5), sc.box(0.7, center=(0.4, 0, 0)), k=0.13),
    "smooth-intersection": lambda: sc.intersection(sc.sphere(0.8), sc.box(1.2), k=0.07),
    "smooth-difference": lambda: sc.difference(sc.box(1.0), sc.sphere(0.6), k=0.21),
    "round": lambda: sc.box(0.8).round(0.07),
    "shell": lambda: sc.sphere(0.8).shell(0.05) - sc.box(2.0, center=(1.0, 0, 0)),
    "translate": lambda: sc.torus(0.5, 0.1).translate((0.1, -0.3, 0.7)),
    "rotate": lambda: sc.box((1, 0.5, 0.3)).rotate(33.3, axis=(1, 2, 3)),
    "scale": lambda: sc.cone(0.5, 1.0).scale(1.37),
    "mirror": lambda: sc.capsule((0.2, 0, 0), (0.5, 0.3, 0)).mirror((1, 1, 0)),
    "shared-named": _shared_named,
    "shared-unnamed": _shared_unnamed,
    "nested": lambda: (sc.rounded_box(1.2, radius=0.2, name="body") - sc.union(
        sc.cylinder(0.2, 2.0).rotate(90, (0, 1, 0)), sc.sphere(0.5, center=(0, 0, 0.6)), k=0.05)
    ).round(0.02).translate((0, 0, 0.5)).scale(0.9),
}
#: A primitive type without a hand-written example gets one from its defaults, off the origin, so a
#: new primitive is checked here without an edit to this file.
_named = {n.type_name for make in EXAMPLES.values() for n in make().walk()}
for _type, _cls in sc.REGISTRY.items():
    if issubclass(_cls, Primitive) and _type not in _named:
        EXAMPLES[_type] = lambda cls=_cls: cls(center=(0.1, -0.2, 0.05))


def _points(rng, n=2000):
    return rng.uniform(-1.5, 1.5, size=(n, 3))


def _assert_same_sdf(a, b, pts):
    for dtype in (np.float32, np.float64):
        p = pts.astype(dtype)
        fa, fb = a.sdf(p), b.sdf(p)
        assert fa.dtype == fb.dtype == dtype
        uint = np.uint32 if dtype == np.float32 else np.uint64
        np.testing.assert_array_equal(fa.view(uint), fb.view(uint))  # bit for bit


def _same_params(a, b):
    pa, pb = a.params(), b.params()
    assert sorted(pa) == sorted(pb)
    for k in pa:
        np.testing.assert_array_equal(np.array(pa[k]), np.array(pb[k]), err_msg=k)


def test_examples_cover_registry():
    used = {n.type_name for make in EXAMPLES.values() for n in make().walk()}
    assert used == set(sc.REGISTRY), f"add examples for {sorted(set(sc.REGISTRY) - used)}"


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_round_trip_file(name, tmp_path, rng):
    body = EXAMPLES[name]()
    path = tmp_path / "scene.json"
    sc.save_scene(body, path)
    loaded = sc.load_scene(path)
    assert loaded.camera is None and loaded.lights is None and loaded.background is None
    assert loaded.body.to_dict() == body.to_dict()
    assert [type(n) for n in loaded.body.walk()] == [type(n) for n in body.walk()]
    _same_params(body, loaded.body)
    _assert_same_sdf(body, loaded.body, _points(rng))
    # Saving again writes the same text: the file is a fixed point.
    sc.save_scene(loaded, tmp_path / "again.json")
    assert (tmp_path / "again.json").read_text() == path.read_text()


@pytest.mark.parametrize("name", ["shared-named", "shared-unnamed"])
def test_shared_nodes_stay_shared(name, tmp_path):
    body = EXAMPLES[name]()
    uses = sum(1 for _ in _all_uses(body))
    assert len(list(body.walk())) < uses  # the example really shares a node
    sc.save_scene(body, tmp_path / "s.json")
    loaded = sc.load_scene(tmp_path / "s.json").body
    assert len(list(loaded.walk())) == len(list(body.walk()))
    assert sorted(loaded.node_keys()) == sorted(body.node_keys())
    # One parameter change moves every use of the shared cylinder.
    key = next(k for k in loaded.params() if k.startswith(("bore.", "cylinder0.")) and k.endswith("radius"))
    loaded.set_params({key: 0.1})
    body.set_params({key: 0.1})
    _assert_same_sdf(body, loaded, np.random.default_rng(3).uniform(-1, 1, (500, 3)))


def _all_uses(n):
    yield n
    for c in n.children:
        yield from _all_uses(c)


def test_unnamed_shared_node_gets_file_only_id(tmp_path):
    body = _shared_unnamed()
    d = sc.scene_to_dict(body)["body"]
    ids = [c.get("id") for c in _dict_nodes(d) if c.get("type") == "cylinder"]
    assert ids == ["cylinder0", "cylinder0"]
    assert "id" not in json.dumps(body.to_dict())


def _dict_nodes(d):
    yield d
    for c in d.get("children", [d["child"]] if "child" in d else []):
        yield from _dict_nodes(c)


def test_identical_unnamed_copies_stay_separate():
    doc = {"format": "sdfcsg-scene", "version": 1,
           "body": {"type": "union", "children": [{"type": "sphere", "radius": 0.5}] * 2}}
    body = sc.scene_from_dict(doc).body
    a, b = body.children
    assert a is not b and sorted(body.params()) == sorted(set(body.params()))


def test_scene_round_trip_with_camera_lights_background(tmp_path, rng):
    cam = sc.Camera(origin=(0.1 + 0.2, 3.3, 1.0 / 3.0), target=(0, 0.05, 0), up=(0, 0, 1), fov=37.5)
    lights = [{"type": "directional", "irradiance": [2.0, 1.5, 1.0], "direction": (-1, -1, -2), "id": "sun"},
              {"type": "point", "intensity": 30.0, "position": [3, -2, 4]},
              {"type": "constant", "radiance": {"type": "rgb", "value": [0.05, 0.06, 0.08]}},
              {"type": "spot", "intensity": 50, "cutoff_angle": 25, "beam_width": 15,
               "to_world": {"translate": [0, 0, 4], "rotate": {"axis": [1, 0, 0], "angle": 180}}}]
    floor = {"type": "rectangle", "bsdf": {"type": "diffuse"},
             "to_world": [[4, 0, 0, 0], [0, 4, 0, 0], [0, 0, 1, -1.25], [0, 0, 0, 1]]}
    scene = sc.Scene(EXAMPLES["nested"](), camera=cam, lights=lights, background=(0.2, 0.3, 0.4),
                     extra_shapes={"floor": floor, "wall": {"type": "disk", "to_world": {"scale": 2}}})
    # A plain [r, g, b] list is turned into Mitsuba's rgb form (Mitsuba reads a list as a vector).
    assert scene.lights[0]["irradiance"] == {"type": "rgb", "value": [2.0, 1.5, 1.0]}
    assert scene.lights[0]["direction"] == [-1.0, -1.0, -2.0]
    sc.save_scene(scene, tmp_path / "full.json")
    loaded = sc.load_scene(tmp_path / "full.json")
    assert loaded.camera == cam  # float64 camera values exact, 0.1 + 0.2 included
    assert loaded.lights == scene.lights
    assert loaded.background == (0.2, 0.3, 0.4)
    assert loaded.extra_shapes == scene.extra_shapes
    assert sc.scene_to_dict(loaded) == sc.scene_to_dict(scene)
    _assert_same_sdf(scene.body, loaded.body, _points(rng))


def test_lights_load_in_mitsuba():
    import mitsuba as mi

    scene = sc.Scene(sc.sphere(1.0), lights=[
        {"type": "directional", "irradiance": [1, 2, 3], "direction": [0, 0, -1]},
        {"type": "point", "intensity": 2, "position": [0, 0, 3]},
        {"type": "spot", "intensity": [1, 1, 1], "cutoff_angle": 30, "beam_width": 20},
        {"type": "constant", "radiance": 0.5}])
    assert sorted(light["type"] for light in scene.lights) == sorted(scene_mod.LIGHT_TYPES)
    for light in scene.lights:
        emitter = mi.load_dict(light)
        assert isinstance(emitter, mi.Emitter)


def test_file_is_readable_and_float32_values_short(tmp_path):
    sc.save_scene(sc.sphere(0.3, albedo=(0.9, 0.1, 0.2)).rotate(45, (1, 1, 0)), tmp_path / "s.json")
    text = (tmp_path / "s.json").read_text()
    assert '"radius": 0.3,' in text and '"albedo": [0.9, 0.1, 0.2]' in text
    assert '"axis": [0.7071067811865475, 0.7071067811865475, 0.0]' in text  # float64 stays full
    assert json.loads(text)["format"] == "sdfcsg-scene"


@given(st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_float32_text_converts_back_exactly(v):
    text = scene_mod._number(scene_mod._F32(float(v)))
    assert np.float32(float(json.loads(text))) == np.float32(v)
    assert np.signbit(np.float32(float(json.loads(text)))) == np.signbit(np.float32(v))


def test_hand_written_file_with_defaults(tmp_path):
    path = tmp_path / "hand.json"
    path.write_text('{"format": "sdfcsg-scene", "version": 1,\n'
                    ' "body": {"type": "difference", "children": [{"type": "box"},\n'
                    '   {"type": "sphere", "radius": 0.6, "albedo": 0.5}]}}\n')
    body = sc.load_scene(path).body
    ref = sc.box() - sc.sphere(0.6, albedo=0.5)
    assert body.to_dict() == ref.to_dict()


def test_save_accepts_pathlike_and_str(tmp_path):
    sc.save_scene(sc.sphere(1.0), str(tmp_path / "a.json"))
    sc.save_scene(sc.Scene(sc.sphere(1.0)), tmp_path / "b.json")
    assert (tmp_path / "a.json").read_text() == (tmp_path / "b.json").read_text()
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o666 & ~umask


def test_save_refuses_clashing_names(tmp_path):
    body = sc.sphere(1.0, name="x") | sc.sphere(2.0, name="x")
    with pytest.raises(sc.SceneError, match="'x'"):
        sc.save_scene(body, tmp_path / "clash.json")
    assert not (tmp_path / "clash.json").exists()


@pytest.mark.parametrize("fail_in", ["fsync", "replace", "write"])
def test_failed_save_keeps_old_file(tmp_path, monkeypatch, fail_in):
    path = tmp_path / "scene.json"
    sc.save_scene(sc.sphere(1.0), path)
    old = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    if fail_in == "write":  # half the text reaches the disk, then the write fails
        real_fdopen = os.fdopen

        class HalfWriter:
            def __init__(self, f):
                self.f = f

            def write(self, text):
                self.f.write(text[: len(text) // 2])
                self.f.flush()
                boom()

            def __getattr__(self, name):
                return getattr(self.f, name)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                self.f.close()

        monkeypatch.setattr(scene_mod.os, "fdopen", lambda *a, **k: HalfWriter(real_fdopen(*a, **k)))
    else:
        monkeypatch.setattr(scene_mod.os, fail_in, boom)
    with pytest.raises(OSError, match="disk full"):
        sc.save_scene(EXAMPLES["nested"](), path)
    monkeypatch.undo()
    assert path.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.json"]  # no temporary left behind


# ---------------------------------------------------------------------------------------------
# Property: random CSG trees round-trip to an identical SDF
# ---------------------------------------------------------------------------------------------

def _f(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


_vec = st.tuples(_f(-0.5, 0.5), _f(-0.5, 0.5), _f(-0.5, 0.5))
_axis = st.tuples(_f(-1, 1), _f(-1, 1), _f(-1, 1)).filter(lambda v: np.linalg.norm(v) > 0.1)
_size = st.tuples(_f(0.2, 1.5), _f(0.2, 1.5), _f(0.2, 1.5))
_albedo = st.tuples(_f(0, 1), _f(0, 1), _f(0, 1))

_leaf = st.one_of(
    st.builds(sc.sphere, _f(0.1, 1.0), center=_vec, albedo=_albedo),
    st.builds(sc.box, _size, center=_vec),
    st.builds(lambda s, t: sc.rounded_box(s, radius=t * 0.45 * min(s)), _size, _f(0.05, 1.0)),
    st.builds(sc.cylinder, _f(0.1, 0.8), _f(0.2, 1.5), center=_vec),
    st.builds(sc.capsule, _vec, _vec, radius=_f(0.05, 0.5)),
    st.builds(lambda R, t, c: sc.torus(R, t * 0.9 * R, center=c), _f(0.2, 1.0), _f(0.05, 1.0), _vec),
    st.builds(sc.cone, _f(0.1, 0.8), _f(0.2, 1.5), top_radius=_f(0, 0.8)),
    st.builds(sc.ellipsoid, _size),
    st.builds(sc.plane, _axis, offset=_f(-0.5, 0.5)),
)
_k = st.one_of(st.just(0.0), _f(0.01, 0.3))


def _grow(kids):
    return st.one_of(
        st.builds(lambda a, b, k: sc.union(a, b, k=k), kids, kids, _k),
        st.builds(lambda ns, k: sc.union(*ns, k=k), st.lists(kids, min_size=3, max_size=4), _k),
        st.builds(lambda a, b, k: sc.intersection(a, b, k=k), kids, kids, _k),
        st.builds(lambda a, b, k: sc.difference(a, b, k=k), kids, kids, _k),
        st.builds(lambda a, r: a.round(r), kids, _f(0, 0.2)),
        st.builds(lambda a, t: a.shell(t), kids, _f(0.01, 0.2)),
        st.builds(lambda a, t: a.translate(t), kids, _vec),
        st.builds(lambda a, ang, ax: a.rotate(ang, ax), kids, _f(-360, 360), _axis),
        st.builds(lambda a, s: a.scale(s), kids, _f(0.3, 3.0)),
        st.builds(lambda a, ax: a.mirror(ax), kids, _axis),
        # The same object used twice (unnamed: written with a file-only id).
        st.builds(lambda a, t: a | a.translate(t), kids, _vec),
    )


_trees = st.recursive(_leaf, _grow, max_leaves=6)
_PTS = np.random.default_rng(2024).uniform(-2, 2, size=(512, 3))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_trees)
def test_random_trees_round_trip(body):
    loaded = sc.scene_from_dict(json.loads(scene_mod.dumps(body))).body
    assert loaded.to_dict() == body.to_dict()
    assert sorted(loaded.node_keys()) == sorted(body.node_keys())
    _assert_same_sdf(body, loaded, _PTS)


def test_deep_trees_save_and_load(tmp_path):
    # A 900-deep transform chain hit Python's recursion limit in save_scene and load_scene.
    body = sc.sphere(0.5)
    for _ in range(900):
        body = body.translate((1e-3, 0.0, 0.0))
    sc.save_scene(body, tmp_path / "deep.json")
    back = sc.load_scene(tmp_path / "deep.json").body
    assert back.depth() == body.depth() == 901
    assert sc.scene_to_dict(back) == sc.scene_to_dict(body)
    # Deeper than the constructors allow, and nested JSON far deeper still: one clear error.
    for n in (2500, 50_000):
        text = '{"type": "translate", "offset": [0, 0, 0], "child": ' * n + '{"type": "sphere", "radius": 1}' + "}" * n
        (tmp_path / "deeper.json").write_text('{"format": "sdfcsg-scene", "version": 1, "body": ' + text + "}")
        with pytest.raises(sc.SceneError, match="nested too deeply|nodes deep"):
            sc.load_scene(tmp_path / "deeper.json")
