"""The command line entry point (subcommands are tested with their modules)."""

import subprocess
import sys

import pytest

import sdfcsg as sc
from sdfcsg import cli


def test_info_prints_versions_variant_and_llvm(capsys, variant):
    assert cli.main(["info"]) == 0
    out = capsys.readouterr().out
    for word in ("sdfcsg", "drjit", "mitsuba", f"variant {variant}", "libLLVM"):
        assert word in out


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "sdfcsg.cli", "info"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "libLLVM" in r.stdout


@pytest.mark.parametrize("res", ["512", "axb", "0x10", "-5x3"])
def test_bad_resolution_names_the_flag(res, capsys):
    with pytest.raises(SystemExit):
        cli.main(["render", "scene.json", "--res", res])
    assert "--res" in capsys.readouterr().err


def test_errors_are_one_line_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": -1}}')
    assert cli.main(["render", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "body.radius" in err and "Traceback" not in err
    assert not (tmp_path / "x.png").exists()


def test_key_errors_are_not_quoted(monkeypatch, capsys):
    def boom(args):
        raise KeyError("params: 'x.y': no such parameter")

    monkeypatch.setattr(cli, "cmd_info", boom)
    assert cli.main(["info"]) == 2
    assert "error: params: 'x.y'" in capsys.readouterr().err


@pytest.mark.parametrize("error", [OSError("disk full"), IsADirectoryError(21, "Is a directory", "out"),
                                   RuntimeError("kernel failed"), MemoryError()])
def test_every_error_is_one_line_with_a_status(monkeypatch, capsys, error):
    def boom(args):
        raise error

    monkeypatch.setattr(cli, "cmd_info", boom)
    assert cli.main(["info"]) in (1, 2)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "sdfcsg info: error:" in err
    with pytest.raises(type(error)):
        cli.main(["--debug", "info"])


def test_fit_errors_are_one_line(monkeypatch, capsys):
    def boom(args):
        raise sc.FitError("iteration 3: non-finite loss nan")

    monkeypatch.setattr(cli, "cmd_fit", boom)
    assert cli.main(["fit", "s.json", "--target", "t.png", "--param", "a.radius", "-o", "o.json"]) == 1
    err = capsys.readouterr().err
    assert "error: iteration 3: non-finite loss nan" in err and "Traceback" not in err


def test_edit_passes_its_arguments_to_the_editor_server(monkeypatch):
    from sdfcsg.editor import server

    seen = {}
    monkeypatch.setattr(server, "serve", lambda path, **kw: seen.update(path=path, **kw) or 0)
    assert cli.main(["edit", "s.json", "--port", "8123", "--no-browser", "--res", "64x48", "--allow-path", "m"]) == 0
    assert seen == {"path": "s.json", "host": "127.0.0.1", "port": 8123, "open_browser": False,
                    "allow_paths": ("m",), "resolution": (64, 48), "warmup": True}
    assert cli.main(["edit", "s.json", "--no-warmup"]) == 0
    assert seen["warmup"] is False


def test_a_directory_as_scene_file(tmp_path, capsys):
    assert cli.main(["render", str(tmp_path), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path) in err and "Traceback" not in err


def test_info_names_the_manifold3d_version(capsys):
    from importlib import metadata

    assert cli.main(["info"]) == 0
    assert f"manifold3d {metadata.version('manifold3d')}" in capsys.readouterr().out


def test_allow_path_widens_where_a_scene_may_reference_files(tmp_path, capsys):
    scenes, meshes = tmp_path / "scenes", tmp_path / "meshes"
    scenes.mkdir()
    meshes.mkdir()
    (meshes / "tri.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n-1 -1 -1\n1 -1 -1\n0 1 -1\n3 0 1 2\n")
    scene = scenes / "scene.json"
    scene.write_text('{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": 0.5},'
                     ' "shapes": {"mesh": {"type": "ply", "filename": "../meshes/tri.ply"}}}')
    out = tmp_path / "out.png"
    assert cli.main(["render", str(scene), "-o", str(out), "--res", "8x8", "--spp", "1"]) == 2
    err = capsys.readouterr().err
    assert "shapes.mesh.filename" in err and "--allow-path" in err and not out.exists()
    assert cli.main(["render", str(scene), "-o", str(out), "--res", "8x8", "--spp", "1",
                     "--allow-path", str(meshes)]) == 0
    assert out.exists()


def test_no_leaked_objects_at_exit(tmp_path):
    # nanobind reports Dr.Jit/Mitsuba objects still alive at interpreter exit (off by default:
    # turned on here), e.g. a scene held by a module-level cache or a reference cycle.
    scene = tmp_path / "s.json"
    scene.write_text('{"format": "sdfcsg-scene", "version": 1, "body": {"type": "sphere", "radius": 0.8, '
                     '"name": "ball"}, "camera": {"origin": [3, 2, 1]}}')
    code = f"""
import sys
import drjit as dr
dr.detail.set_leak_warnings(True)
from sdfcsg.cli import main
assert main(["render", {str(scene)!r}, "--res", "16x12", "--spp", "1", "-o", {str(tmp_path / "t.exr")!r}]) == 0
assert main(["fit", {str(scene)!r}, "--target", {str(tmp_path / "t.exr")!r}, "--param", "ball.radius",
             "--iterations", "2", "-o", {str(tmp_path / "f.json")!r}]) == 0
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "leaked" not in r.stderr, r.stderr
