"""Atomic file writes: every file sdfcsg writes (scene files, meshes, images, compare sheets).

The new content goes to a temporary file next to the target (created with ``O_EXCL``), is
flushed to disk with ``fsync`` and moved over the target with ``os.replace``: readers see the old
file or the new one, never a partial one, and a failed write leaves the old file as it was.

Modes: a new file gets ``0o666 & ~umask`` (as ``open(path, "w")`` would); a replaced file keeps
its mode. A symbolic link is written through (its target is replaced, the link stays).

Temporary names are ``.<name>~sdfcsg-<host>-<pid>-<token><ext>``: they end with the target's
extension (writers such as OpenImageIO and matplotlib pick the format from it) and name the
process that made them. A process killed mid-write leaves its temporary file behind; the next
write of the same target removes such files when their process is gone (on this host), or when
they are older than :data:`STALE_AGE_S` (a process id can be reused by an unrelated process).
"""

from __future__ import annotations

import os
import re
import socket
import stat
import time
import zlib
from typing import Callable

#: A temporary file of ours older than this is stale even if a process with its id runs.
STALE_AGE_S = 3600.0
#: Characters of the target's name kept in a temporary name (names are limited to 255 bytes).
_NAME_KEEP = 120


def _host_tag() -> str:
    return f"{zlib.crc32(socket.gethostname().encode('utf-8', 'replace')):08x}"


def _split(path: str) -> tuple[str, str, str]:
    folder, base = os.path.split(path)
    return folder or ".", base, os.path.splitext(base)[1]


def _temp_pattern(base: str, ext: str) -> re.Pattern:
    return re.compile(rf"\.{re.escape(base[:_NAME_KEEP])}~sdfcsg-(?P<host>[0-9a-f]{{8}})-(?P<pid>\d+)-[0-9a-f]{{8}}"
                      rf"{re.escape(ext)}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    except (OverflowError, ValueError):
        return False  # not a process id of this system
    return pid > 0


def remove_stale_temps(path) -> list[str]:
    """Remove the temporary files of ours left next to ``path`` by writes that died; their names.

    A temporary file is stale when the process named in it no longer runs (judged only for
    files made on this host) or it is older than :data:`STALE_AGE_S`. Files that cannot be
    removed are left; nothing else in the folder is touched.
    """
    folder, base, ext = _split(os.fspath(path))
    pat, host, now = _temp_pattern(base, ext), _host_tag(), time.time()
    # Earlier sdfcsg versions' names, judged by age alone: save_scene's ".<name>.<pid>.<n>.tmp"
    # (no host in it), and mesh export's and the compare sheet's mkstemp ".sdfcsg-<random><ext>".
    legacy = [re.compile(rf"\.{re.escape(base)}\.\d+\.\d+\.tmp")]
    if ext:
        legacy.append(re.compile(rf"\.sdfcsg-[a-z0-9_]{{8}}{re.escape(ext)}"))
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for e in entries:
        m = pat.fullmatch(e.name)
        if m is not None and int(m["pid"]) == os.getpid():
            continue
        if m is None and not any(p.fullmatch(e.name) for p in legacy):
            continue
        try:
            st = e.stat(follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode):
                continue
            dead = m is not None and m["host"] == host and not _pid_alive(int(m["pid"]))
            if dead or now - st.st_mtime > STALE_AGE_S:
                os.unlink(e.path)
                removed.append(e.path)
        except OSError:
            continue
    return removed


def _create_temp(folder: str, base: str, ext: str) -> tuple[int, str]:
    stem = f".{base[:_NAME_KEEP]}~sdfcsg-{_host_tag()}-{os.getpid()}-"
    for _ in range(100):
        tmp = os.path.join(folder, f"{stem}{os.urandom(4).hex()}{ext}")
        try:
            # 0o666: the umask decides a new file's mode, as for open(path, "w").
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{os.path.join(folder, base)}: could not create a temporary file next to it")


def _fsync_dir(folder: str) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on folders; the data itself is synced
    finally:
        os.close(fd)


def write_atomic(path, data: bytes | str | Callable[[str], object], *, encoding: str = "utf-8") -> str:
    """Write ``data`` to ``path`` atomically (see the module docstring); returns the path.

    ``data``: bytes, text (encoded with ``encoding``), or a function ``write(tmp_path)`` that
    writes the file at ``tmp_path`` itself (for writers that take a file name; the name ends
    with ``path``'s extension). If writing fails, the temporary file is removed, ``path`` is
    left as it was and the error propagates. The folder must exist.
    """
    path = os.fspath(path)
    if isinstance(data, str):
        data = data.encode(encoding)
    if not (isinstance(data, (bytes, bytearray, memoryview)) or callable(data)):
        raise TypeError(f"data: expected bytes, str or a function of the temporary path, got {type(data).__name__}")
    real = os.path.realpath(path)
    folder, base, ext = _split(real)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{path}: folder {folder!r} does not exist")
    try:
        old_mode = stat.S_IMODE(os.stat(real).st_mode)
    except FileNotFoundError:
        old_mode = None
    remove_stale_temps(real)
    fd, tmp = _create_temp(folder, base, ext)
    try:
        mode = old_mode if old_mode is not None else stat.S_IMODE(os.fstat(fd).st_mode)
        if callable(data):
            os.close(fd)
            fd = -1
            data(tmp)
            fd = os.open(tmp, os.O_RDONLY)
        else:
            f, fd = os.fdopen(fd, "wb"), -1
            with f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        if fd >= 0:
            os.fsync(fd)
            os.close(fd)
            fd = -1
        os.chmod(tmp, mode)  # also undoes a writer that made its own file under our name
        os.replace(tmp, real)
        tmp = None
    finally:
        if fd >= 0:
            os.close(fd)
        if tmp is not None:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
    _fsync_dir(folder)
    return path
