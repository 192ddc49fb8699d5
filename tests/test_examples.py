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
