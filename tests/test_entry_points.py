"""Every console script in pyproject.toml starts and explains itself."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"].items())


@pytest.mark.parametrize("name, target", SCRIPTS, ids=[n for n, _ in SCRIPTS])
def test_console_script_help(name, target):
    exe = Path(sys.executable).parent / name
    assert exe.is_file(), f"{name} is not installed in this environment (pip install -e .)"
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.lstrip().startswith("usage:") and name in r.stdout
    assert "(default: None)" not in r.stdout, "build the parser with selector.help_format.HelpFormatter"


def test_every_entry_point_names_a_main_function():
    for name, target in SCRIPTS:
        module, _, func = target.partition(":")
        assert func == "main", f"{name}: {target}"
        assert (ROOT / (module.replace(".", "/") + ".py")).is_file(), f"{name}: {module} not found"
