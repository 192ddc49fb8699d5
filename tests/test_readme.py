"""Every code block of README.md runs as written.

```python blocks: a block that starts with ``import sdfcsg`` starts a program; the blocks after
it (until the next such block) continue it, as a reader runs them. Each program runs in a fresh
Python process in a temporary folder, each block compiled with its README line numbers (a
traceback points into README.md). ```bash blocks: every command but the set-up ones runs in a
temporary folder that links the repository's ``examples/`` and ``.venv`` (``sdfcsg`` on PATH).
"""

import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.realpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
README = os.path.join(ROOT, "README.md")
#: Commands not run: they set up the machine or run this very suite.
SETUP = (re.compile(r"^bash \.ci/setup\b"), re.compile(r"^(\.venv/bin/)?python -m pytest\b"))

DRIVER = """
import json, sys
ns = {"__name__": "__main__"}
for line, code in json.load(open(sys.argv[1])):
    print(f"README.md:{line}", file=sys.stderr, flush=True)
    exec(compile("\\n" * (line - 1) + code, sys.argv[2], "exec"), ns)
"""


def code_blocks(lang):
    """(first code line, code) of every ```lang block of README.md, in order."""
    lines = open(README, encoding="utf-8").read().split("\n")
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip() == f"```{lang}":
            j = next(k for k in range(i + 1, len(lines)) if lines[k].strip() == "```")
            out.append((i + 2, "\n".join(lines[i + 1:j]) + "\n"))
            i = j
        i += 1
    return out


def programs():
    """The python blocks grouped into programs (see the module docstring)."""
    progs = []
    for line, code in code_blocks("python"):
        if re.match(r"\s*import sdfcsg\b", code) or not progs:
            progs.append([])
        progs[-1].append((line, code))
    return progs


def commands():
    """(README line, command) of every bash command but the set-up ones."""
    out = []
    for line, code in code_blocks("bash"):
        for k, text in enumerate(code.splitlines()):
            for cmd in text.split("&&"):
                cmd = cmd.split(" #")[0].strip()
                if cmd and not cmd.startswith("#") and not any(p.match(cmd) for p in SETUP):
                    out.append((line + k, cmd))
    return out


def _env():
    env = dict(os.environ)
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def _fail(what, r):
    tail = "\n".join((r.stdout + r.stderr).splitlines()[-40:])
    pytest.fail(f"{what} failed (exit {r.returncode}):\n{tail}")


def test_readme_has_code():
    assert len(code_blocks("python")) >= 4 and len(commands()) >= 5
    # every program starts with its imports (the blocks after its first one continue it)
    assert all(code.lstrip().startswith(("import", "from")) for code in (p[0][1] for p in programs()))


@pytest.mark.slow
@pytest.mark.parametrize("prog", programs(), ids=lambda p: f"line{p[0][0]}")
def test_readme_python_runs(prog, tmp_path):
    import json

    (tmp_path / "blocks.json").write_text(json.dumps(prog))
    (tmp_path / "driver.py").write_text(DRIVER)
    r = subprocess.run([sys.executable, "driver.py", "blocks.json", README], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=600)
    if r.returncode:
        _fail(f"README.md python blocks at lines {[line for line, _ in prog]}", r)


#: Commands that serve until interrupted (the editor): started, checked, then stopped with Ctrl+C.
SERVES = re.compile(r"^(\.venv/bin/)?sdfcsg edit\b")


def _serve(line, cmd, cwd):
    """Run a serving command as written: it must print its URL, serve the page there, and stop
    cleanly on SIGINT (the README's Ctrl+C)."""
    import select
    import signal
    import time
    import urllib.request

    env = {**_env(), "BROWSER": "true"}  # (webbrowser runs $BROWSER: no window in the test)
    p = subprocess.Popen(cmd, shell=True, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, start_new_session=True)
    seen, url, deadline = [], None, time.monotonic() + 120
    try:
        while url is None and time.monotonic() < deadline and p.poll() is None:
            if select.select([p.stdout], [], [], 1.0)[0]:
                text = p.stdout.readline()
                seen.append(text)
                m = re.search(r"http://\S+token=\S+", text)
                url = m.group(0) if m else None
        assert url, f"README.md:{line}: {cmd!r} printed no URL:\n{''.join(seen)[-2000:]}"
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"viewport" in r.read()
    finally:
        os.killpg(p.pid, signal.SIGINT)
        try:
            rc = p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            raise
    assert rc in (0, 130, -signal.SIGINT), f"README.md:{line}: {cmd!r} exited {rc} on Ctrl+C"


@pytest.mark.slow
def test_readme_commands_run(tmp_path):
    os.symlink(os.path.join(ROOT, "examples"), tmp_path / "examples")
    os.symlink(sys.prefix, tmp_path / ".venv")
    for line, cmd in commands():
        if SERVES.match(cmd):
            _serve(line, cmd, tmp_path)
            continue
        r = subprocess.run(cmd, shell=True, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
        if r.returncode:
            _fail(f"README.md:{line}: {cmd!r}", r)
    for name in ("out.png", "body.stl", "sheet.png", "fitted.json"):
        assert (tmp_path / name).is_file(), name
