"""docs/adding-a-task.md, followed literally: its files, its install, its commands.

The package's files are the page's code blocks marked ``file=NAME``, so page and test cannot
drift. The page's install goes into a private target directory that only this test's
subprocesses see (``PYTHONPATH``), not into the shared environment: other tests, running
beside it, load the registry from that environment and would meet an entry point whose
module their interpreter cannot import. pip cannot put an editable install in a target, so
the page's ``-e`` is dropped here. Slow (about 10-20 s).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "adding-a-task.md"
BIOMILL = Path(sys.executable).parent / "biomill"
BLOCK = re.compile(r"^```\w+ file=(\S+)\n(.*?)^```$", re.S | re.M)
COMMAND = re.compile(r"^\$ (.+)$", re.M)


def doc_files() -> dict[str, str]:
    return dict(BLOCK.findall(DOC.read_text(encoding="utf-8")))


def doc_commands() -> list[str]:
    return COMMAND.findall(DOC.read_text(encoding="utf-8"))


TARGET: dict[str, str] = {}  # the private install directory, set by ``installed``


def run(args: list[str]) -> subprocess.CompletedProcess[str]:
    env = {**os.environ}
    if "dir" in TARGET:
        env["PYTHONPATH"] = os.pathsep.join([TARGET["dir"], env.get("PYTHONPATH", "")])
    return subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)


@pytest.fixture
def installed(tmp_path: Path) -> Iterator[Path]:
    pkg = tmp_path / "my-lab-task"
    pkg.mkdir()
    for name, text in doc_files().items():
        (pkg / name).write_text(text, encoding="utf-8")
    install = doc_commands()[0].split()
    assert install[:2] == ["pip", "install"] and install[-2:] == ["-e", "./my-lab-task"]
    target = tmp_path / "site"
    done = run([sys.executable, "-m", *install[:-2], "--target", str(target), str(pkg)])
    assert done.returncode == 0, done.stderr
    TARGET["dir"] = str(target)
    try:
        yield pkg
    finally:
        TARGET.clear()


def test_the_page_has_the_files_and_commands_it_describes() -> None:
    files = doc_files()
    assert set(files) == {"pyproject.toml", "my_lab_task.py"}
    assert '[project.entry-points.biomill]\nmy_task = "my_lab_task"' in files["pyproject.toml"]
    assert "@hookimpl" in files["my_lab_task.py"]
    assert doc_commands()[:3] == [
        "pip install --no-deps --no-build-isolation -e ./my-lab-task",
        "biomill plugins --json",
        "biomill task show my_window --json",
    ]


@pytest.mark.slow
def test_walk_through(installed: Path) -> None:
    listed = run([str(BIOMILL), "plugins", "--json"])
    assert listed.returncode == 0, listed.stderr
    rows = json.loads(listed.stdout)
    mine = [r for r in rows if r["kind"] == "task" and r["name"] == "my_window"]
    assert mine == [
        {
            "kind": "task",
            "name": "my_window",
            "distribution": "my-lab-task",
            "plugin": "my_task",
            "description": "A round window on the egg, shifted along its long axis.",
        }
    ]

    # The registry itself, in a fresh interpreter (this one predates the install).
    direct = run(
        [
            sys.executable,
            "-c",
            "from biomill_core.registry import Registry\n"
            "from biomill_core.interfaces import PriorSource, Task\n"
            "r = Registry.load()\n"
            "t = r.get(Task, 'my_window')\n"
            "a = r.get(PriorSource, t.default_components()['prior']).load()\n"
            "c = t.constraint(a)\n"
            "print(len(c.contour), c.contour.closed, float(c.thickness.depths_mm.mean()))",
        ]
    )
    assert direct.returncode == 0, direct.stderr
    points, closed, mean = direct.stdout.split()
    assert (int(points), closed, float(mean)) == (160, "True", pytest.approx(0.32))

    shown = run([str(BIOMILL), "task", "show", "my_window", "--json"])
    assert shown.returncode == 0, shown.stderr
    summary = json.loads(shown.stdout)
    assert summary["task"] == "my_window" and summary["prior"] == "egg_average"
    assert (summary["points"], summary["closed"], summary["regions"]) == (160, True, {})
    assert summary["thickness_mm"] == pytest.approx({"min": 0.32, "mean": 0.32, "max": 0.32})

    bad_command = doc_commands()[3]
    assert bad_command == "biomill task show my_window --set radius_mm=9 --json"
    bad = run([str(BIOMILL), *bad_command.split()[1:]])
    assert bad.returncode == 2
    page = DOC.read_text(encoding="utf-8")
    assert f"$ {bad_command}\n{bad.stderr.strip()}\n" in page  # the error the page shows
    assert "radius_mm must lie in [1, 4] mm, got 9.0" in bad.stderr
