"""Every code block of the README and of docs/ runs.

Python blocks run as written, in order, one namespace per page. A shell
command is checked without its minutes of work: ``pip install`` names extras
that exist, a ``python -m stgjax...`` command's arguments pass its own
``parse`` (the flags exist and their values are valid), and any other command
is run with ``--help``, whose output must list every flag the docs give it. A
shell command the test does not know fails, so a new block cannot go
unchecked."""

from __future__ import annotations

import importlib
import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
# python -m <module>: the function that checks its command line
PARSERS = {
    "stgjax.bench": "stgjax.bench.table",
    "stgjax.bench.sumo": "stgjax.bench.sumo",
    "stgjax.bench.highway": "stgjax.bench.highway",
    "stgjax.train": "stgjax.train",
    "stgjax.commonroad": "stgjax.commonroad.__main__",
}
SETUP = ("python3 -m venv .venv", ". .venv/bin/activate", "python -m pytest")


def blocks(page: Path, language: str) -> list[str]:
    return [code for lang, code in FENCE.findall(page.read_text()) if lang == language]


def commands(page: Path) -> list[str]:
    """The shell commands of a page's bash blocks: lines joined at ``\\``,
    comments dropped, split at ``&&``."""
    out = []
    for code in blocks(page, "bash"):
        for line in code.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip()
            if line and not line.startswith("#"):
                out += [part.strip() for part in line.split("&&")]
    return out


def test_every_page_has_checked_blocks():
    # the docs have the pages the README's index names, and their blocks are found
    names = {p.name for p in PAGES}
    for page in ("installation.md", "planner.md", "closed-loop.md", "design.md"):
        assert page in names
    for page in ("results.md", "reproducing.md", "architecture.md", "changelog.md"):
        assert page in names
    assert len(blocks(ROOT / "README.md", "python")) == 2
    assert "python -m stgjax.bench" in commands(ROOT / "README.md")


def _extras() -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return set(project["optional-dependencies"])


def _check(command: str, tmp_path: Path) -> None:
    argv = shlex.split(command)
    if command.startswith(SETUP) or argv[:2] == ["jupyter", "lab"]:
        return
    if argv[:3] == ["pip", "install", "--no-deps"] and argv[3] == "-r":
        assert (ROOT / argv[4]).is_file(), command
        return
    if argv[:3] == ["pip", "install", "-e"]:
        spec = argv[3]
        assert spec == "." or re.fullmatch(r"\.\[[\w,]+\]", spec), command
        wanted = set(spec[2:-1].split(",")) if spec != "." else set()
        assert wanted <= _extras(), f"{command}: no such extra {wanted - _extras()}"
        return
    if argv[:2] == ["python", "-m"] and argv[2] in PARSERS:
        args = argv[3:]
        if "--out" not in args and argv[2] != "stgjax.train":  # a writable --out
            args += ["--out", str(tmp_path / "out")]
        importlib.import_module(PARSERS[argv[2]]).parse(args)
        return
    known = argv[:2] == ["python", "-m"] and argv[2] == "stgjax.scenarios"
    known |= argv[0] == "python" and argv[1].startswith("benchmarks/")
    assert known, f"a shell command the docs test does not know: {command}"
    head = argv[:4] if argv[2:3] == ["stgjax.scenarios"] else argv[:2]
    env = dict(os.environ, STGJAX_CACHE=str(tmp_path / "cache"))
    out = subprocess.run(
        [sys.executable, *head[1:], "--help"], capture_output=True, text=True, cwd=ROOT, env=env
    )
    assert out.returncode == 0, (command, out.stderr[-2000:])
    for flag in (a for a in argv if a.startswith("--")):
        assert flag in out.stdout, f"{command}: {flag} is not one of its flags"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_shell_commands(page, tmp_path):
    for command in commands(page):
        _check(command, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize(
    "page", [p for p in PAGES if blocks(p, "python")], ids=lambda p: p.name
)  # fmt: skip
def test_python_blocks_run(page, tmp_path, monkeypatch, capsys):
    # SUMO scenarios into a fresh cache; figures need no display
    monkeypatch.setenv("STGJAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    for i, code in enumerate(blocks(page, "python")):
        exec(compile(code, f"{page.name} block {i + 1}", "exec"), namespace)
    assert capsys.readouterr().out  # every page's examples print what they show


def _block(page: Path, heading: str) -> str:
    """The first python block after ``heading`` on ``page``."""
    text = page.read_text()
    return re.search(r"```python\n(.*?)```", text[text.index(heading) :], re.S).group(1)


@pytest.mark.slow
def test_the_adapter_loop_drives_as_the_page_says(capsys):
    names: dict = {}
    code = _block(ROOT / "docs" / "closed-loop.md", "## Your own simulator")
    exec(compile(code, "closed-loop.md", "exec"), names)
    ego, cars = names["ego"], names["cars"]
    # 3 s from 25 m/s behind a car at 20 m/s 60 m ahead: progress, no contact,
    # and the ego in a lane (within 0.5 m of a centre)
    assert ego[0] > 50.0
    reach = np.array([5.0, 2.0])
    assert not np.any(np.all(np.abs(cars - ego[:2]) < reach, axis=1))
    assert np.min(np.abs(ego[1] - np.array([-4.0, 0.0, 4.0]))) < 0.5
    assert "compiled in" in capsys.readouterr().out
    # the scores of the trace, checked against it
    s = names["s"]
    assert s["progress"] == pytest.approx(ego[0], abs=1e-6)
    assert not s["collision"] and s["lane_offset"] < 0.5
