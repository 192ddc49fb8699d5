"""Every scene file of the gallery loads, renders and survives a save/load round trip."""

import glob
import os

import numpy as np
import pytest

import sdfcsg as sc

EXAMPLES = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "examples", "*.json")))


def test_gallery_is_not_empty():
    assert len(EXAMPLES) >= 3


@pytest.mark.parametrize("path", EXAMPLES, ids=os.path.basename)
def test_example_renders(path, tmp_path):
    scene = sc.load_scene(path)
    img = sc.render(scene, resolution=(48, 36), spp=1, seed=0)
    assert img.shape == (36, 48, 3) and np.all(np.isfinite(img))
    mask = sc.render(scene, resolution=(48, 36), spp=1, aov="mask")
    assert mask.mean() > 0.02, "the body should be in view"
    sc.save_scene(scene, tmp_path / "again.json")
    again = sc.load_scene(tmp_path / "again.json")
    assert again.body.to_dict() == scene.body.to_dict()


def test_edit_loop_example_runs(capsys):
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), "..", "examples", "edit_loop.py")
    spec = importlib.util.spec_from_file_location("edit_loop", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    stats = mod.main(res=32, frames=3)
    assert len(stats) == 3 and stats[0][1] == 1.0
    assert all(0.0 < f < 1.0 for _, f in stats[1:])  # later frames trace only part of the image
    assert "incremental" in capsys.readouterr().out


ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def _load(path, name):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tracked_bytes(patterns):
    return {p: open(p, "rb").read() for pat in patterns for p in sorted(glob.glob(os.path.join(ROOT, pat)))}


def test_make_gallery_writes_the_output_folder_by_default():
    mod = _load(os.path.join(ROOT, "examples", "make_gallery.py"), "make_gallery")
    tracked = _tracked_bytes(["examples/*.json", "examples/images/*.png"])
    written = mod.main(["--res", "16x12", "--spp", "1"])
    out = os.path.realpath(os.path.join(ROOT, "examples", "output"))
    assert len(written) == 2 * len(mod.SCENES)
    assert all(os.path.dirname(os.path.realpath(p)) == out and os.path.isfile(p) for p in written)
    assert _tracked_bytes(["examples/*.json", "examples/images/*.png"]) == tracked  # the gallery untouched
    assert sc.load_scene(os.path.join(out, "holes.json")).body.to_dict() == sc.load_scene(
        os.path.join(ROOT, "examples", "holes.json")).body.to_dict()


def test_output_folders_are_ignored_by_git():
    import subprocess

    for path in ("examples/output/x.png", "benchmarks/output/results.json"):
        r = subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT)
        assert r.returncode == 0, path


def test_bench_perf_writes_the_output_folder_unless_asked(tmp_path):
    import json
    import sys

    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    try:
        import bench_perf
    finally:
        sys.path.pop(0)
    tracked = os.path.realpath(os.path.join(ROOT, "benchmarks", "results.json"))
    default = bench_perf.results_path()
    assert os.path.realpath(os.path.dirname(default)) == os.path.realpath(os.path.join(ROOT, "benchmarks", "output"))
    assert os.path.realpath(bench_perf.results_path(tracked=True)) == tracked
    assert bench_perf.results_path(str(tmp_path / "r.json"), tracked=True) == str(tmp_path / "r.json")
    # Rewriting a results file keeps the top-level keys other benchmarks wrote into it.
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"eval": {"old": 1}, "mesh": {"kept": True}}))
    bench_perf.write_results({"config": {}, "eval": {"new": 2}}, str(path))
    assert json.loads(path.read_text()) == {"config": {}, "eval": {"new": 2}, "mesh": {"kept": True}}
