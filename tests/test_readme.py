"""Every code block of README.md runs.

Python blocks run in order in one namespace per section, as a reader would paste them. Shell blocks:
each ``recipes/*.py`` or ``benchmarks/*.py`` command runs with hydra's ``--cfg job`` (the config it
would run with, composed and printed, nothing trained or evaluated) or, without hydra, ``--help``; each ``make``
target must exist in the Makefile. The python blocks drive the simulator: the module is ``sim``.
"""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
pytestmark = pytest.mark.sim


def _blocks(language: str) -> list[tuple[str, str]]:
    """``(section title, code)`` of every fenced block in ``language``."""
    blocks, section = [], "top"
    fence = re.compile(r"^```(\w*)\n(.*?)^```$", re.S | re.M)
    text = README.read_text()
    heads = [(m.start(), m.group(1)) for m in re.finditer(r"^#+ (.*)$", text, re.M)]
    for m in fence.finditer(text):
        section = next((title for pos, title in reversed(heads) if pos < m.start()), "top")
        if m.group(1) == language:
            blocks.append((section, m.group(2)))
    return blocks


def _sections() -> list[str]:
    return list(dict.fromkeys(section for section, _ in _blocks("python")))


@pytest.mark.parametrize("section", _sections())
def test_the_python_blocks_of_each_section_run(section, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    namespace: dict = {"__name__": "readme"}
    for title, code in _blocks("python"):
        if title == section:
            exec(compile(code, f"README.md ({title})", "exec"), namespace)  # noqa: S102


def _commands() -> list[str]:
    commands = []
    for _, code in _blocks("bash"):
        joined = re.sub(r"\\\n\s*", " ", code)
        for line in joined.splitlines():
            line = line.split("  #", 1)[0].strip()
            if line and not line.startswith("#"):
                commands.append(line)
    return commands


@pytest.mark.parametrize("command", _commands())
def test_each_shell_command_names_something_that_exists_and_composes(command):
    words = shlex.split(command)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    while words and "=" in words[0] and not words[0].startswith(("-", ".")):  # VAR=value prefixes
        key, value = words.pop(0).split("=", 1)
        env[key] = value
    if words[0] == "make":
        targets = re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(), re.M)
        assert set(words[1:]) <= set(targets), f"{command}: no such make target"
        return
    if words[:3] == [".venv/bin/python", "-m", "pip"] or words[:2] == ["pip", "install"]:
        return  # installing is what `make` does on every CI run
    script = next((w for w in words if w.endswith(".py")), None)
    assert script is not None and (ROOT / script).is_file(), f"{command}: names no script of the repository"
    if words[0] == "torchrun":
        return  # torchrun launches the df_train command that is composed on its own line
    args = [sys.executable, *words[1:]] if words[0].endswith("python") else [sys.executable, *words]
    probe = ["--cfg", "job"] if "@hydra.main" in (ROOT / script).read_text() else ["--help"]
    done = subprocess.run(args + probe, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, f"{command}\n{done.stderr[-2000:]}"
