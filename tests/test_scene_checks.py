"""Native shapes and lights: one dialect for the scene file, ``Scene``, ``render`` and ``fit``;
scene files as untrusted input (what a file may reference, and what an error may show)."""

import copy
import json
import os

import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg.scene_checks import MAX_FILE_BYTES, FileAccess, SceneError, check_shapes

SECRET = "root:s3cr3t-token:19000"
RES = (16, 12)


def _doc(shapes=None, lights=None):
    d = {"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": 0.5}}
    if shapes is not None:
        d["shapes"] = shapes
    if lights is not None:
        d["lights"] = lights
    return d


def _write(folder, doc, name="scene.json"):
    path = os.path.join(folder, name)
    with open(path, "w") as f:
        json.dump(doc, f)
    return path


def _ply(path, triangles=1, text=None):
    """A small ASCII PLY mesh (one triangle) or a file with a PLY header line and ``text``."""
    with open(path, "w") as f:
        if text is not None:
            f.write(f"ply\n{text}\n")
            return path
        f.write("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                "-1 -1 -1\n1 -1 -1\n0 1 -1\n3 0 1 2\n")
    return path


FLOOR = {"type": "rectangle", "to_world": {"scale": 3},
         "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}
LIGHTS = [{"type": "point", "intensity": 5.0, "position": [2, 2, 2]},
          {"type": "constant", "radiance": [0.2, 0.2, 0.2]}]


def _nulled(obj, prefix=""):
    """(JSON path, copy of obj with that field set to null) for every field below ``obj``."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj)
    for k, v in items:
        path = f"{prefix}.{k}" if isinstance(obj, dict) else f"{prefix}[{k}]"
        c = copy.deepcopy(obj)
        c[k] = None
        yield path, c
        if isinstance(v, (dict, list)):
            for sub, cv in _nulled(v, path):
                c = copy.deepcopy(obj)
                c[k] = cv
                yield sub, c


@pytest.mark.parametrize("path, shape", list(_nulled(FLOOR, "shapes.floor")))
def test_null_in_a_native_shape_is_a_scene_error(tmp_path, path, shape):
    # A null reaching mi.load_dict crashed the process.
    with pytest.raises(SceneError) as info:
        sc.load_scene(_write(tmp_path, _doc(shapes={"floor": shape})))
    assert info.value.path == path
    with pytest.raises(SceneError) as info:
        sc.render(sc.sphere(0.5), shapes={"floor": shape}, resolution=RES, spp=1)
    assert info.value.path == path


@pytest.mark.parametrize("path, lights", list(_nulled(LIGHTS, "lights")))
def test_null_in_a_light_is_refused_by_scene_render_and_fit(tmp_path, path, lights):
    with pytest.raises(SceneError) as info:
        sc.load_scene(_write(tmp_path, _doc(lights=lights)))
    assert info.value.path == path
    with pytest.raises(SceneError) as info:
        sc.Scene(sc.sphere(0.5), lights=lights)
    assert info.value.path == path
    with pytest.raises(SceneError) as info:
        sc.render(sc.sphere(0.5), lights=lights, resolution=RES, spp=1)
    assert info.value.path == path
    target = np.zeros((RES[1], RES[0], 3), np.float32)
    with pytest.raises(SceneError) as info:
        sc.fit(sc.sphere(0.5, name="b"), targets=[(sc.Camera(), target)], params=["b.radius"], iterations=1,
               lights=lights, progress=False)
    assert info.value.path == path


def test_render_and_scene_speak_one_light_dialect():
    lights = [{"type": "constant", "radiance": [0.2, 0.2, 0.2]}]  # a plain list: failed inside Mitsuba
    direct = sc.render(sc.sphere(0.5), lights=lights, resolution=RES, spp=1)
    via_scene = sc.render(sc.Scene(sc.sphere(0.5), lights=lights), resolution=RES, spp=1)
    np.testing.assert_array_equal(direct, via_scene)
    assert direct.max() > 0
    for call in (lambda b: sc.render(b, lights=[{"type": "constant", "radiace": 1.0}], resolution=RES, spp=1),
                 lambda b: sc.Scene(b, lights=[{"type": "constant", "radiace": 1.0}])):
        with pytest.raises(SceneError, match=r"lights\[0\]\.radiace: unknown field"):
            call(sc.sphere(0.5))
    with pytest.raises(SceneError, match=r"lights\[0\]\.type: expected a light type name"):
        sc.render(sc.sphere(0.5), lights=[{"type": ["point"]}], resolution=RES, spp=1)


@pytest.mark.parametrize("shape, path, words", [
    ({"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": -1}}, "shapes.floor.bsdf.reflectance", "[0, 1]"),
    ({"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": [0.5, 2.0, 0.5]}},
     "shapes.floor.bsdf.reflectance", "[0, 1]"),
    ({"type": "rectangle", "to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]},
     "shapes.floor.to_world", "singular"),
    ({"type": "rectangle", "to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]},
     "shapes.floor.to_world", "affine"),
    ({"type": "rectangle", "sizee": 2}, "shapes.floor.sizee", "unknown field"),
    ({"type": "sphere", "radius": 0}, "shapes.floor.radius", "> 0"),
    ({"type": "rectangle", "flip_normals": 1}, "shapes.floor.flip_normals", "true or false"),
    ({"type": "rectangle", "bsdf": {"type": "conductor"}}, "shapes.floor.bsdf.type", "unknown BSDF type"),
    ({"type": "rectangle", "emitter": {"type": "area", "radiance": -2}}, "shapes.floor.emitter.radiance", ">= 0"),
    ({"type": "sdfcsg_body", "body": "sdfcsg-body-0"}, "shapes.floor.type", "not native shapes"),
])
def test_bad_native_shape_fields_fail_at_load_with_the_path(tmp_path, shape, path, words):
    with pytest.raises(SceneError) as info:
        sc.load_scene(_write(tmp_path, _doc(shapes={"floor": shape})))
    assert info.value.path == path and words in str(info.value)


def test_registry_keys_are_not_addressable_from_files(tmp_path):
    live = sc.sphere(0.3)
    key = sc.csg_shape(live)["body"]
    with pytest.raises(SceneError, match="not native shapes"):
        sc.load_scene(_write(tmp_path, _doc(shapes={"spy": {"type": "sdfcsg_body", "body": key}})))
    with pytest.raises(SceneError, match="not native shapes"):
        sc.render(sc.sphere(0.5), shapes={"spy": {"type": "sdfcsg_body", "body": key}}, resolution=RES, spp=1)


def test_light_ids_must_not_clash_with_the_renderers_ids():
    with pytest.raises(SceneError) as info:
        sc.render(sc.sphere(0.5), lights=[{"type": "constant", "id": "body"}], resolution=RES, spp=1)
    assert info.value.path == "lights[0].id" and "body" in str(info.value)
    with pytest.raises(SceneError) as info:
        sc.render(sc.sphere(0.5), lights=[{"type": "constant", "id": "floor"}], shapes={"floor": FLOOR},
                  resolution=RES, spp=1)
    assert info.value.path == "shapes.floor"


# ---------------------------------------------------------------------------------------------
# Files a scene references
# ---------------------------------------------------------------------------------------------

def _mesh_doc(name):
    return _doc(shapes={"mesh": {"type": "ply", "filename": name}})


def test_file_names_resolve_against_the_scene_folder(tmp_path, monkeypatch):
    scenes = tmp_path / "scenes"
    (scenes / "meshes").mkdir(parents=True)
    _ply(scenes / "meshes" / "tri.ply")
    path = _write(scenes, _mesh_doc("meshes/tri.ply"))
    monkeypatch.chdir(tmp_path)  # not the scene's folder
    scene = sc.load_scene(path)
    assert scene.extra_shapes["mesh"]["filename"] == str(scenes / "meshes" / "tri.ply")
    assert sc.render(scene, camera=sc.Camera(origin=(0, 0, 5), up=(0, 1, 0)), resolution=RES, spp=1).max() > 0
    # Saved elsewhere in the folder the name stays relative to the new file; the copy loads.
    sc.save_scene(scene, scenes / "meshes" / "copy.json")
    assert json.loads((scenes / "meshes" / "copy.json").read_text())["shapes"]["mesh"]["filename"] == "tri.ply"
    assert sc.load_scene(scenes / "meshes" / "copy.json").extra_shapes == scene.extra_shapes


@pytest.mark.parametrize("name", ["../outside.ply", "{outside}", "link.ply", "sub/../../outside.ply"])
def test_references_outside_the_scene_folder_are_refused(tmp_path, name):
    scenes = tmp_path / "scenes"
    (scenes / "sub").mkdir(parents=True)
    outside = _ply(tmp_path / "outside.ply")
    os.symlink(outside, scenes / "link.ply")
    path = _write(scenes, _mesh_doc(name.format(outside=outside)))
    with pytest.raises(SceneError, match="outside the scene's folder") as info:
        sc.load_scene(path)
    assert info.value.path == "shapes.mesh.filename"
    # allow_paths widens the boundary.
    scene = sc.load_scene(path, allow_paths=[tmp_path])
    assert scene.extra_shapes["mesh"]["filename"] == str(outside)


@pytest.mark.parametrize("name, words", [
    ("/etc/shadow", "outside"), ("/dev/zero", "outside"), ("/proc/self/fd/0", "outside"),
])
def test_system_files_are_refused_without_reading_them(tmp_path, name, words):
    with pytest.raises(SceneError, match=words):
        sc.load_scene(_write(tmp_path, _mesh_doc(name)))
    # Even where the folder is allowed, only regular files of a known format are read.
    with pytest.raises(SceneError, match="expected a .ply file|not a regular file"):
        sc.load_scene(_write(tmp_path, _mesh_doc(name)), allow_paths=["/"])


def test_special_files_inside_the_folder_are_refused(tmp_path):
    os.mkfifo(tmp_path / "pipe.ply")  # opening a FIFO for reading blocks forever
    with pytest.raises(SceneError, match="not a regular file"):
        sc.load_scene(_write(tmp_path, _mesh_doc("pipe.ply")))
    (tmp_path / "dir.ply").mkdir()
    with pytest.raises(SceneError, match="not a regular file"):
        sc.load_scene(_write(tmp_path, _mesh_doc("dir.ply")))
    with pytest.raises(SceneError, match="no such file"):
        sc.load_scene(_write(tmp_path, _mesh_doc("missing.ply")))


def test_files_over_the_size_limit_are_refused(tmp_path):
    big = tmp_path / "big.ply"
    with open(big, "wb") as f:
        f.write(b"ply\n")
        f.truncate(MAX_FILE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(SceneError, match="more than the limit"):
        sc.load_scene(_write(tmp_path, _mesh_doc("big.ply")))
    small = FileAccess.confined(tmp_path, max_bytes=10)
    _ply(tmp_path / "tri.ply")
    with pytest.raises(SceneError, match="more than the limit of 10"):
        check_shapes({"m": {"type": "ply", "filename": "tri.ply"}}, "shapes", small)


def test_errors_never_show_file_contents(tmp_path):
    # Not a PLY file at all: refused by its first bytes.
    (tmp_path / "secret.ply").write_text(SECRET + "\n")
    with pytest.raises(SceneError) as info:
        sc.load_scene(_write(tmp_path, _mesh_doc("secret.ply")))
    assert "not a PLY file" in str(info.value) and SECRET not in str(info.value)
    # A PLY header line, then garbage: Mitsuba's own message quotes the token; ours does not.
    _ply(tmp_path / "garbage.ply", text=SECRET)
    scene = sc.load_scene(_write(tmp_path, _mesh_doc("garbage.ply")))
    with pytest.raises(SceneError) as info:
        sc.render(scene, resolution=RES, spp=1)
    assert info.value.path == "shapes.mesh.filename" and SECRET not in str(info.value)
    assert "secret" not in str(info.value).lower()


def test_texture_files_are_checked_too(tmp_path):
    (tmp_path / "tex.png").write_text(SECRET)
    shape = {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": {"type": "bitmap", "filename": "tex.png"}}}
    with pytest.raises(SceneError) as info:
        sc.load_scene(_write(tmp_path, _doc(shapes={"floor": shape})))
    assert info.value.path == "shapes.floor.bsdf.reflectance.filename" and SECRET not in str(info.value)
    shape["bsdf"]["reflectance"]["filename"] = "../tex.png"
    with pytest.raises(SceneError, match="outside"):
        sc.load_scene(_write(tmp_path, _doc(shapes={"floor": shape})))
