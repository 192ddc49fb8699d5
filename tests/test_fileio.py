"""Atomic writes: modes, stale temporary files, failures; and every writer of sdfcsg uses them."""

import os
import signal
import stat
import subprocess
import sys
import time

import numpy as np
import pytest

import sdfcsg as sc
from sdfcsg import fileio

FILEIO = fileio.__file__

# A child that starts an atomic write of ``target`` and hangs inside it (the temporary file
# exists), as a process killed mid-write would leave it. It loads fileio.py alone (stdlib only).
HANG = """
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("fileio", sys.argv[1])
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
def write(tmp):
    open(tmp, "wb").write(b"partial")
    print("ready", flush=True)
    time.sleep(600)
m.write_atomic(sys.argv[2], write)
"""


def mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask():
    """``umask(m)`` sets the process umask; the old one comes back after the test."""
    old = os.umask(0o022)
    yield os.umask
    os.umask(old)


def others(folder, *keep):
    return sorted(p for p in os.listdir(folder) if p not in keep)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_new_file_mode_follows_umask(tmp_path, umask, mask):
    umask(mask)
    for name, data in (("a.txt", "text"), ("b.bin", b"\x00\x01"), ("c.dat", lambda t: open(t, "wb").write(b"x"))):
        fileio.write_atomic(tmp_path / name, data)
        assert mode(tmp_path / name) == 0o666 & ~mask, name
    assert (tmp_path / "a.txt").read_text() == "text"
    assert (tmp_path / "c.dat").read_bytes() == b"x"
    assert others(tmp_path, "a.txt", "b.bin", "c.dat") == []


def test_replaced_file_keeps_mode(tmp_path, umask):
    umask(0o077)
    path = tmp_path / "a.txt"
    path.write_text("old")
    os.chmod(path, 0o640)
    fileio.write_atomic(path, "new")
    assert path.read_text() == "new" and mode(path) == 0o640


def test_writes_through_a_symlink(tmp_path):
    (tmp_path / "real.txt").write_text("old")
    os.symlink("real.txt", tmp_path / "link.txt")
    fileio.write_atomic(tmp_path / "link.txt", "new")
    assert os.path.islink(tmp_path / "link.txt")
    assert (tmp_path / "real.txt").read_text() == "new"


def test_temporary_name_keeps_the_extension(tmp_path):
    seen = []

    def write(tmp):
        seen.append(tmp)
        open(tmp, "w").write("x")

    fileio.write_atomic(tmp_path / "image.final.png", write)
    assert len(seen) == 1 and seen[0].endswith(".png") and os.path.dirname(seen[0]) == str(tmp_path)
    assert not os.path.exists(seen[0])


def test_failing_write_keeps_old_file(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("old")
    os.chmod(path, 0o604)

    def write(tmp):
        open(tmp, "w").write("half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        fileio.write_atomic(path, write)
    assert path.read_text() == "old" and mode(path) == 0o604
    assert others(tmp_path, "a.txt") == []
    with pytest.raises(TypeError, match="data"):
        fileio.write_atomic(path, 3.5)
    with pytest.raises(FileNotFoundError, match="folder"):
        fileio.write_atomic(tmp_path / "missing" / "a.txt", "x")
    assert path.read_text() == "old"


def test_stale_temp_of_killed_writer_removed(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text("old")
    child = subprocess.Popen([sys.executable, "-c", HANG, FILEIO, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        (tmp,) = others(tmp_path, "scene.json")
        # While its writer runs, a temporary file is not touched by other writes.
        fileio.write_atomic(path, "second")
        assert others(tmp_path, "scene.json") == [tmp]
        os.kill(child.pid, signal.SIGKILL)
        child.wait(30)
        assert path.read_text() == "second"
        (tmp_path / "unrelated.json.tmp").write_text("not ours")
        (tmp_path / f".other.json{tmp[len('.scene.json'):]}").write_text("another target's")
        fileio.write_atomic(path, "third")
        assert path.read_text() == "third"
        assert others(tmp_path, "scene.json") == sorted([f".other.json{tmp[len('.scene.json'):]}",
                                                         "unrelated.json.tmp"])
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(30)


def test_old_temp_removed_even_if_its_process_id_runs(tmp_path):
    # The process id in a temporary name may be reused: past STALE_AGE_S the file goes anyway.
    path = tmp_path / "mesh.stl"
    child = subprocess.Popen([sys.executable, "-c", HANG, FILEIO, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        (tmp,) = others(tmp_path)
        old = time.time() - fileio.STALE_AGE_S - 60
        os.utime(tmp_path / tmp, (old, old))
        fileio.write_atomic(path, b"solid")
        assert others(tmp_path) == ["mesh.stl"]
    finally:
        child.kill()
        child.wait(30)


def test_earlier_versions_temps_removed_by_age(tmp_path):
    # save_scene wrote ".<name>.<pid>.<n>.tmp", mesh export and the compare sheet mkstemp's
    # ".sdfcsg-<8 chars><ext>": no host to judge the process by, so only old ones go.
    old = time.time() - fileio.STALE_AGE_S - 60
    names = {"stale": [".scene.json.4242.0.tmp", ".sdfcsg-ab12_x9z.json"],
             "kept": [".scene.json.4243.1.tmp", ".sdfcsg-k3j2h1g0.stl", ".other.json.4242.0.tmp", "notes.tmp"]}
    for name in names["stale"] + names["kept"]:
        (tmp_path / name).write_text("partial")
        if name in names["stale"] or name.startswith((".sdfcsg-k3", ".other", "notes")):
            os.utime(tmp_path / name, (old, old))  # old, but another target's, extension or naming
    fileio.write_atomic(tmp_path / "scene.json", "{}")
    assert sorted(others(tmp_path)) == sorted(names["kept"] + ["scene.json"])


# -- every writer of sdfcsg ---------------------------------------------------------------------

def _save_scene(path):
    sc.save_scene(sc.sphere(0.5), path)


def _save_image(path):
    sc.save_image(path, np.full((4, 6, 3), 0.5, dtype=np.float32))


def _export(path):
    sc.sphere(0.5).export(path, edge_length=0.1)


def _sheet(path):
    from sdfcsg.compare import write_sheet

    img = (np.ones((8, 8)), np.ones((8, 8)))
    write_sheet(path, [img], [img], "t")


WRITERS = {"scene.json": _save_scene, "image.png": _save_image, "image.exr": _save_image,
           "body.stl": _export, "body.glb": _export, "sheet.png": _sheet}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_writers_are_atomic_and_honour_modes(tmp_path, umask, name):
    write = WRITERS[name]
    path = tmp_path / name
    umask(0o022)
    write(path)
    assert mode(path) == 0o644  # mkstemp's files were 0o600
    os.chmod(path, 0o664)
    write(path)
    assert mode(path) == 0o664
    assert others(tmp_path, name) == []
