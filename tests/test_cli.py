"""The command line entry point (subcommands are tested with their modules)."""

import subprocess
import sys

import pytest

from sdfcsg import cli


def test_info_prints_versions_and_llvm(capsys):
    assert cli.main(["info"]) == 0
    out = capsys.readouterr().out
    for word in ("sdfcsg", "drjit", "mitsuba", "llvm_ad_rgb", "libLLVM"):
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
