"""The plugin story users need: a separate distribution adds a task and a boundary perceiver."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from biomill_core.interfaces import BoundaryPerceiver, Task
from biomill_core.registry import Registry

MODULE = '''
"""A lab's own task and perceiver, shipped as a separate distribution."""
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from biomill_core.component import ComponentSpec, NoConfig
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import BoundaryPerceiver, Task
from biomill_core.values import (
    Anatomy,
    BoundaryEstimate,
    MillingSample,
    ProbeResponse,
    TaskConstraint,
)


@dataclass(frozen=True)
class SlotConfig:
    length_mm: float = 2.0


class Slot(Task):
    def __init__(self, config: SlotConfig) -> None:
        self.config = config

    @property
    def specimen(self) -> str:
        return "egg"

    def default_components(self) -> Mapping[str, str]:
        return {"prior": "egg_average"}

    def constraint(self, anatomy: Anatomy) -> TaskConstraint:
        raise NotImplementedError("not needed to list the plugin")


class PeakForce(BoundaryPerceiver):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def estimate(
        self, probes: Sequence[ProbeResponse], milling: Sequence[MillingSample]
    ) -> BoundaryEstimate:
        g = np.array([float(p.force_n.max() < 0.1) for p in probes])
        idx = np.array([p.path_index for p in probes])
        return BoundaryEstimate(g, float(g.mean()), float(g.std()), idx)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(Task, "lab_slot", Slot, SlotConfig, "A straight slot (my lab)."),
        ComponentSpec(BoundaryPerceiver, "peak_force", PeakForce, NoConfig, "Peak-force rule."),
    ]
'''


@pytest.fixture()
def plugin_path(tmp_path: Path) -> Path:
    """The distribution exposed through its entry point on a temporary path.

    A dist-info folder beside the module is what installing a wheel with
    ``[project.entry-points.biomill] my_lab = "my_lab_milling"`` leaves; putting the folder
    on the path makes importlib.metadata find it, without touching the shared environment
    that other tests run in at the same time.
    """
    (tmp_path / "my_lab_milling.py").write_text(textwrap.dedent(MODULE))
    info = tmp_path / "my_lab_milling-0.0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-lab-milling\nVersion: 0.0.1\n")
    (info / "entry_points.txt").write_text("[biomill]\nmy_lab = my_lab_milling\n")
    return tmp_path


def test_installed_distribution_adds_a_task_and_a_perceiver(
    plugin_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    biomill = Path(sys.executable).with_name("biomill")
    env = {**os.environ, "PYTHONPATH": str(plugin_path)}
    out = subprocess.run(
        [str(biomill), "plugins", "--json"], check=True, capture_output=True, text=True, env=env
    )
    rows = json.loads(out.stdout)
    mine = {(r["kind"], r["name"]): r for r in rows if r["distribution"] == "my-lab-milling"}
    assert set(mine) == {("task", "lab_slot"), ("perceiver", "peak_force")}
    assert mine[("task", "lab_slot")]["description"] == "A straight slot (my lab)."

    monkeypatch.syspath_prepend(str(plugin_path))
    reg = Registry.load()
    task = reg.get(Task, "lab_slot")
    perceiver = reg.get(BoundaryPerceiver, "peak_force")
    assert type(task).__name__ == "Slot" and task.specimen == "egg"
    assert type(perceiver).__name__ == "PeakForce"
