"""Debian's chromium for Playwright and ``sdfcsg edit`` in a subprocess: shared by
test_editor_browser.py and benchmarks/bench_editor.py (which puts tests/ on its path)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(__file__), "..")
CHROMIUM = "/usr/lib/chromium/chromium"
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run"]


def chromium_path() -> str | None:
    """The browser binary of Debian's chromium package (as ``dpkg -L chromium`` lists it)."""
    if os.path.exists(CHROMIUM):
        return CHROMIUM
    try:
        files = subprocess.run(["dpkg", "-L", "chromium"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in files.splitlines():
        if line.endswith("/chromium") and "/lib/" in line and os.access(line, os.X_OK):
            return line
    return None


def start_editor(scene, *extra, timeout=120, env=None):
    """``sdfcsg edit scene --no-browser`` in a subprocess; returns (process, url). Its output is
    read on a thread into ``proc.output`` (a pipe nobody reads would block the editor once full)
    and shown when a test fails (see :func:`editor_output`)."""
    import queue
    import threading

    env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    proc = subprocess.Popen([sys.executable, "-m", "sdfcsg.cli", "edit", str(scene), "--no-browser", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    proc.output = []
    lines = queue.Queue()

    def drain():
        for line in proc.stdout:
            proc.output.append(line)
            lines.put(line)
        lines.put(None)

    threading.Thread(target=drain, daemon=True).start()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            break
        if line is None:
            break
        m = re.search(r"sdfcsg edit: (http://\S+)", line)
        if m:
            return proc, m.group(1)
    proc.kill()
    raise AssertionError("the editor did not start:\n" + "".join(proc.output))


def editor_output(proc) -> str:
    """The editor's output so far (its last 60 lines), for failure messages."""
    return "".join(proc.output[-60:])


def stop_editor(proc):
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
