"""scripts/readme_results.py: the README's results table is rebuilt from results directories.

The trials are a seeded stand-in written through the real campaign store (``run_campaign``),
so the script reads what an experiment writes; the unit of sampling is the trial.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from biomill_core.cli import parse_cli_options
from biomill_core.registry import Registry
from biomill_plugins.experiments.campaign import CampaignOptions, Job, run_campaign
from biomill_plugins.experiments.cochleostomy import CochleostomyExpConfig
from biomill_plugins.experiments.cranial import CranialConfig
from biomill_plugins.experiments.faults import FaultsConfig
from biomill_plugins.experiments.trials import Trial
from biomill_plugins.experiments.window import WindowConfig

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "readme_results.py"

MANIFEST = """
[[entry]]
name = "window"
argv = ["experiment", "window", "--trials", "3", "--controller", "state_adaptive",
        "--controller", "open_loop"]
groups = ["state_adaptive", "open_loop"]
unit = "egg"

[[entry]]
name = "cochleostomy"
argv = ["experiment", "cochleostomy", "--trials", "20"]
groups = ["open_loop_drill"]
unit = "cochlea"
"""

HEAD = "# title\n\n| part | status |\n| --- | --- |\n| hand | written |\n\n"
TAIL = "\n\nDocs: the rest.\n"


@pytest.fixture(scope="module")
def script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("readme_results", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["readme_results"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@dataclass(frozen=True)
class _WindowStandIn(CampaignOptions):
    trials: int = 3
    controller: tuple[str, ...] = ("state_adaptive", "open_loop")


def _trial(registry: Registry, overrides: Sequence[str], seed: int) -> Trial:
    if "state_adaptive" in overrides:  # 2 of 3 successes, 1 damage
        outcome = ("success", "success", "membrane_damage")[seed]
    else:
        outcome = "incomplete"
    return Trial(seed, outcome, 2 * seed, 10.0 + seed, 1.0, None, ("S_open",), {})


def _results(root: Path, date: str = "2026-12-23", commit: str = "abc1234") -> Path:
    jobs = [Job(f"{c}/{s}", (c,), s) for c in ("state_adaptive", "open_loop") for s in range(3)]
    out = root / "window"
    run_campaign(Registry([]), "window", _WindowStandIn(workers=1, out=str(out)), jobs, _trial)
    (out / "provenance.json").write_text(json.dumps({"date": date, "commit": commit}))
    return root


def _files(tmp: Path) -> tuple[Path, Path]:
    manifest, readme = tmp / "results.toml", tmp / "README.md"
    manifest.write_text(MANIFEST)
    readme.write_text(f"{HEAD}<!-- results:begin -->\nstale figures\n<!-- results:end -->{TAIL}")
    return manifest, readme


def test_the_table_is_rebuilt_between_the_markers_only(
    script: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    manifest, readme = _files(tmp_path)
    root = _results(tmp_path / "results")
    args = ["--from", str(root), "--manifest", str(manifest), "--readme", str(readme)]
    assert script.main(args) == 0
    text = readme.read_text()
    head, rest = text.split("<!-- results:begin -->\n")
    block, tail = rest.split("\n<!-- results:end -->")
    assert head == HEAD and tail == TAIL  # the hand-written text is untouched
    assert "stale figures" not in block
    rows = [line for line in block.splitlines() if line.startswith("| ")][1:]  # no header
    # 2 of 3: Clopper-Pearson 95 % [0.094, 0.992]; 1 of 3: [0.008, 0.906]; refinements 0, 2, 4
    assert rows[1] == (
        "| window: state_adaptive | `biomill experiment window --trials 3 --controller "
        "state_adaptive --controller open_loop` | 3 (egg) | 2/3 [0.09, 0.99] | 1/3 [0.01, 0.91] "
        "| 0/3 [0.00, 0.71] | 0/3 [0.00, 0.71] |  | 2.00 | 11.0 | success 100%, damage 0%, "
        "incomplete 0% of 20; 2.95 refinements; 23.8 min | 2026-12-23, abc1234 |"
    )
    assert rows[2].startswith("| window: open_loop | same | 3 (egg) | 0/3 [0.00, 0.71] |")
    assert "success 25%, damage 30%, incomplete 45% of 20; 16.5 min" in rows[2]
    # an entry without a results directory is never given a figure
    assert rows[3].startswith("| cochleostomy: open_loop_drill | `biomill experiment")
    assert "| not run |  |  |" in rows[3] and "not in the paper" in rows[3]
    assert rows[0].startswith("| --- |") and len(rows) == 4
    assert script.main(args) == 0 and readme.read_text() == text  # the same results, the same page


def test_results_run_otherwise_than_the_command_say_so(script: ModuleType, tmp_path: Path) -> None:
    manifest, readme = _files(tmp_path)
    manifest.write_text(MANIFEST.replace('"--trials", "3"', '"--trials", "5"'))
    root = _results(tmp_path / "results")
    assert (
        script.main(["--from", str(root), "--manifest", str(manifest), "--readme", str(readme)])
        == 0
    )
    assert "2026-12-23, abc1234; run with trials 3, not the command's" in readme.read_text()


def test_bad_input_is_one_line_and_exit_1(
    script: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    manifest, readme = _files(tmp_path)
    before = readme.read_text()
    files = ["--manifest", str(manifest), "--readme", str(readme)]

    def fails(*args: str) -> str:
        assert script.main([*args, *files]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("readme_results: ")
        assert readme.read_text() == before
        return err

    (tmp_path / "notres" / "window").mkdir(parents=True)  # no trials.jsonl in it
    assert "not a results directory" in fails("--from", str(tmp_path / "notres"))
    (tmp_path / "empty").mkdir()
    assert "holds no entry's results directory" in fails("--from", str(tmp_path / "empty"))
    root = _results(tmp_path / "results")
    capsys.readouterr()  # the campaign's progress bar
    assert "is itself one campaign's results" in fails("--from", str(root / "window"))
    assert "unknown entry 'nope'; valid: window, cochleostomy" in fails(
        "--run", str(tmp_path / "r"), "--only", "nope"
    )
    readme.write_text("no markers here\n")
    before = readme.read_text()
    assert "needs one <!-- results:begin -->" in fails("--from", str(root))


def test_the_committed_manifest_names_real_options(script: ModuleType) -> None:
    configs = {
        "window": WindowConfig,
        "cranial": CranialConfig,
        "cochleostomy": CochleostomyExpConfig,
        "faults": FaultsConfig,
    }
    entries = script.load_manifest(SCRIPT.parents[1] / "docs" / "results.toml")
    assert [e.name for e in entries] == list(configs)
    for e in entries:  # each command parses as `biomill experiment` would parse it
        parse_cli_options(configs[e.experiment], list(e.argv[2:]), e.name)


def test_run_passes_out_and_workers_and_records_the_commit(
    script: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    manifest, readme = _files(tmp_path)
    real = subprocess.run
    ran: list[list[str]] = []

    def fake(argv: list[str], **kw: Any) -> Any:
        if argv[0] == "git":
            return real(argv, **kw)
        ran.append(argv[1:])  # the campaign itself: the stand-in, into --out
        out = Path(argv[argv.index("--out") + 1])
        _results(out.parent)
        (out / "provenance.json").unlink()
        return subprocess.CompletedProcess(argv, 0)

    monkeypatch.setattr(script.subprocess, "run", fake)
    root = tmp_path / "r"
    args = ["--run", str(root), "--only", "window", "--workers", "2"]
    assert script.main([*args, "--manifest", str(manifest), "--readme", str(readme)]) == 0
    assert ran == [
        [
            *("experiment", "window", "--trials", "3", "--controller", "state_adaptive"),
            *("--controller", "open_loop", "--out", str(root / "window"), "--workers", "2"),
        ]
    ]
    record = json.loads((root / "window" / "provenance.json").read_text())
    head = real(
        ["git", "-C", str(SCRIPT.parent), "rev-parse", "--short", "HEAD"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    assert record["commit"] == head and isinstance(record["dirty"], bool)
    assert f"| {record['date']}, {head}" in readme.read_text()
