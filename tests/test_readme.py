"""Every code block of README.md and docs/*.md runs as written, and their links resolve.

```python blocks: a block that starts with ``import sdfcsg`` starts a program; the blocks after
it in the same file (until the next such block) continue it, as a reader runs them. Each program
runs in a fresh Python process in a temporary folder, each block compiled with its file's line
numbers (a traceback points into README.md or the docs page). ```bash blocks: every command but
the set-up ones runs in a temporary folder that links the repository's ``examples/`` and
``.venv`` (``sdfcsg`` on PATH); commands that serve until interrupted (the editor) are started,
checked and stopped. Blocks of any other language (```text, indented code) are shown, not run:
that is where long-running commands (the benchmarks) and formats go.
"""

import glob
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.realpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
README = os.path.join(ROOT, "README.md")
#: The documents whose code runs: the README first, then the docs pages.
DOCS = [README] + sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
#: Documents whose links are checked (the docs, and the benchmarks' page they link to).
LINKED = DOCS + [os.path.join(ROOT, "benchmarks", "README.md")]
#: Commands not run: they set up the machine or run this very suite.
SETUP = (re.compile(r"^bash \.ci/setup\b"), re.compile(r"^(\.venv/bin/)?python -m pytest\b"))

DRIVER = """
import json, os, sys
ns = {"__name__": "__main__"}
for line, code in json.load(open(sys.argv[1])):
    print(f"{os.path.basename(sys.argv[2])}:{line}", file=sys.stderr, flush=True)
    exec(compile("\\n" * (line - 1) + code, sys.argv[2], "exec"), ns)
"""


def _rel(path):
    return os.path.relpath(path, ROOT)


def code_blocks(lang, path=README):
    """(first code line, code) of every ```lang block of the document ``path``, in order."""
    lines = open(path, encoding="utf-8").read().split("\n")
    out, i = [], 0
    while i < len(lines):
        if lines[i].strip() == f"```{lang}":
            j = next(k for k in range(i + 1, len(lines)) if lines[k].strip() == "```")
            out.append((i + 2, "\n".join(lines[i + 1:j]) + "\n"))
            i = j
        i += 1
    return out


def programs(path=README):
    """The python blocks of one document grouped into programs (see the module docstring)."""
    progs = []
    for line, code in code_blocks("python", path):
        if re.match(r"\s*import sdfcsg\b", code) or not progs:
            progs.append([])
        progs[-1].append((line, code))
    return progs


def all_programs():
    """(document, program) of every document's programs."""
    return [(path, prog) for path in DOCS for prog in programs(path)]


def commands(path=README):
    """(line, command) of every bash command of one document but the set-up ones."""
    out = []
    for line, code in code_blocks("bash", path):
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
    # the README keeps its example and the Mitsuba one; the details' code lives in docs/
    assert len(code_blocks("python")) >= 2 and len(commands()) >= 5
    assert sum(len(code_blocks("python", path)) for path in DOCS) >= 4
    # every program starts with its imports (the blocks after its first one continue it)
    assert all(prog[0][1].lstrip().startswith(("import", "from")) for _, prog in all_programs())


def _slug(heading):
    """GitHub's anchor of a markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(path):
    text = open(path, encoding="utf-8").read()
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)  # (no headings inside code)
    return {_slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, re.M)}


@pytest.mark.parametrize("path", LINKED, ids=_rel)
def test_doc_links_resolve(path):
    """Every relative link (and image) of the documents names a file of the repository, and an
    anchor names a heading of that file."""
    text = re.sub(r"`[^`\n]*`", "", open(path, encoding="utf-8").read())
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links or path != README
    for link in links:
        if re.match(r"[a-z]+:", link):
            continue
        target, _, anchor = link.partition("#")
        full = os.path.normpath(os.path.join(os.path.dirname(path), target)) if target else path
        assert os.path.exists(full), f"{_rel(path)}: link {link!r}: no file {_rel(full)}"
        if anchor:
            assert anchor in _anchors(full), f"{_rel(path)}: link {link!r}: no heading #{anchor} in {_rel(full)}"


@pytest.mark.parametrize("path", [README, os.path.join(ROOT, "docs", "architecture.md")], ids=_rel)
def test_architecture_names_existing_paths(path):
    """The folders and files that the Architecture tables name exist (a move shows up here)."""
    text = open(path, encoding="utf-8").read()
    section = text[text.index("Architecture"):]
    names = set(re.findall(r"^\| `([\w./]+)`", section, re.M)) | set(re.findall(r"`((?:sdfcsg|integrators)/[\w./]*)`",
                                                                                   section))
    assert len(names) >= 6, names
    for name in names:
        assert os.path.exists(os.path.join(ROOT, name)) or os.path.exists(os.path.join(ROOT, name + ".py")), \
            f"{_rel(path)} names {name!r}, which is not in the repository"


@pytest.mark.slow
@pytest.mark.parametrize("doc,prog", all_programs(), ids=lambda x: _rel(x) if isinstance(x, str) else f"line{x[0][0]}")
def test_readme_python_runs(doc, prog, tmp_path):
    import json

    (tmp_path / "blocks.json").write_text(json.dumps(prog))
    (tmp_path / "driver.py").write_text(DRIVER)
    r = subprocess.run([sys.executable, "driver.py", "blocks.json", doc], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=600)
    if r.returncode:
        _fail(f"{_rel(doc)} python blocks at lines {[line for line, _ in prog]}", r)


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
        assert url, f"{line}: {cmd!r} printed no URL:\n{''.join(seen)[-2000:]}"
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"viewport" in r.read()
    finally:
        os.killpg(p.pid, signal.SIGINT)
        try:
            rc = p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            raise
    assert rc in (0, 130, -signal.SIGINT), f"{line}: {cmd!r} exited {rc} on Ctrl+C"


@pytest.mark.slow
def test_readme_commands_run(tmp_path):
    os.symlink(os.path.join(ROOT, "examples"), tmp_path / "examples")
    os.symlink(sys.prefix, tmp_path / ".venv")
    for doc in DOCS:
        for line, cmd in commands(doc):
            if SERVES.match(cmd):
                _serve(f"{_rel(doc)}:{line}", cmd, tmp_path)
                continue
            r = subprocess.run(cmd, shell=True, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
            if r.returncode:
                _fail(f"{_rel(doc)}:{line}: {cmd!r}", r)
    for name in ("out.png", "body.stl", "sheet.png", "fitted.json"):
        assert (tmp_path / name).is_file(), name
