"""Reports of a results directory: rates with exact intervals, figures, bad directories.

The unit of sampling is the trial; the trials are a seeded stand-in written through the real
campaign store (``run_campaign``), so the report reads what an experiment writes.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from biomill_core.errors import InputError
from biomill_core.registry import Registry
from biomill_plugins.experiments.campaign import RESULTS, CampaignOptions, Job, run_campaign
from biomill_plugins.experiments.report import render
from biomill_plugins.experiments.stats import clopper_pearson
from biomill_plugins.experiments.trials import Trial


def test_clopper_pearson_matches_the_exact_interval() -> None:
    lo, hi = clopper_pearson(20, 20)
    # 20 of 20 at 95 %: the lower bound solves p^20 = 0.025
    assert lo == pytest.approx(0.025 ** (1 / 20), abs=1e-9) and hi == 1.0
    assert clopper_pearson(0, 16) == (0.0, pytest.approx(1 - 0.025 ** (1 / 16), abs=1e-9))
    lo, hi = clopper_pearson(5, 20)
    assert lo < 0.25 < hi and (lo, hi) == (
        pytest.approx(0.0866, abs=1e-4),
        pytest.approx(0.491, abs=1e-3),
    )
    with pytest.raises(ValueError, match="0 <= k <= n"):
        clopper_pearson(3, 2)


def _trial(registry: Registry, overrides: Sequence[str], seed: int) -> Trial:
    outcome = (
        "success" if "controller=good" in overrides else ("incomplete", "membrane_damage")[seed % 2]
    )
    ev = {"max_overcut_mm": 0.001 * seed}
    return Trial(seed, outcome, seed % 3, 10.0 + seed, 1.0, None, ("S_open",), ev)


def _campaign(root: Path) -> Path:
    jobs = [Job(f"{c}/{s}", (f"controller={c}",), s) for c in ("good", "bad") for s in range(20)]
    out = root / "run"
    run_campaign(Registry([]), "window", CampaignOptions(workers=1, out=str(out)), jobs, _trial)
    return out


def test_a_report_shows_every_group_with_its_intervals_and_figures(tmp_path: Path) -> None:
    page = render(_campaign(tmp_path)).read_text()
    # 20 of 20 successes: 100 % [83 %, 100 %]; 10 of 20 damaged: [27 %, 73 %]
    assert "100% [83%, 100%] (20)" in page
    assert "50% [27%, 73%] (10)" in page
    assert "paper: open_loop" in page  # the window experiment's paper rows beside ours
    assert len(re.findall(r"<img [^>]*src='data:image/png;base64,", page)) == 3
    assert page.count("<tr><td>good/") == 20 and page.count("<tr><td>bad/") == 20


@pytest.mark.parametrize("content", [None, b"", b"\x00\xff garbage\n", b'{"kind": "header"}\n'])
def test_a_directory_that_holds_no_results_is_one_clear_error(
    tmp_path: Path, content: bytes | None
) -> None:
    if content is not None:
        (tmp_path / RESULTS).write_bytes(content)
    with pytest.raises(InputError, match=str(tmp_path)):
        render(tmp_path)


@pytest.mark.slow
def test_the_report_renders_in_a_browser_with_its_figures(tmp_path: Path) -> None:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:  # CI installs it (scripts/dev test); its absence is a set-up error
        pytest.fail("chromium is not installed: run scripts/dev test, or apt-get install chromium")
    page = render(_campaign(tmp_path))
    shot = tmp_path / "report.png"
    subprocess.run(
        [
            chromium,
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            f"--screenshot={shot}",
            "--window-size=1100,1400",
            page.as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    from PIL import Image

    rgb = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    # matplotlib's first colour (the success bars, #1f77b4) is drawn where a person sees it
    blue = np.all(np.abs(rgb - [31, 119, 180]) < 12, axis=2)
    assert blue.sum() > 500, "the rates figure is not on the rendered page"
