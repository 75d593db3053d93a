from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BIOMILL = str(Path(sys.executable).with_name("biomill"))


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([BIOMILL, *args], capture_output=True, text=True, timeout=300)


def test_version() -> None:
    from biomill_core import __version__

    out = _run("--version")
    assert out.returncode == 0 and __version__ in out.stdout


def test_plugins_json_lists_kind_name_distribution_description() -> None:
    out = _run("plugins", "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    assert isinstance(rows, list) and rows
    for row in rows:
        assert {"kind", "name", "distribution", "description"} <= set(row)
    assert {"kind": "recorder", "name": "rerun"}.items() <= next(
        r for r in rows if r["name"] == "rerun"
    ).items()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("run", "no_such_task"), "unknown task 'no_such_task'; valid:"),
        (("run", "x", "--seed", "many"), "'many' is not a valid integer"),
        (("nonsense",), "No such command 'nonsense'"),
        (("experiment", "no_such_experiment"), "unknown experiment 'no_such_experiment'"),
        (("run", "x", "--set", "novalue"), "expected KEY=VALUE"),
    ],
)
def test_user_mistakes_are_one_line_and_exit_2(args: tuple[str, ...], needle: str) -> None:
    out = _run(*args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("biomill: error: ") and needle in lines[0]
    assert "Traceback" not in out.stderr


def test_bad_config_file_is_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "run.toml"
    cfg.write_text('seed = 1\nbogus_role = "x"\n')
    out = _run("run", "anything", "--config", str(cfg))
    assert out.returncode == 2
    assert "unknown config key 'bogus_role'; valid: seed, task, backend" in out.stderr
    missing = _run("run", "anything", "--config", str(tmp_path / "nope.toml"))
    assert missing.returncode != 0 and "does not exist" in missing.stderr


def test_an_experiments_help_lists_its_options_with_types_and_defaults() -> None:
    out = _run("experiment", "window", "--help")
    assert out.returncode == 0, out.stderr
    assert "--trials                     int (default 20)" in out.stdout
    assert "--controller                 str, repeatable (default open_loop state_adaptive)" in (
        out.stdout
    )
    assert "--workers" in out.stdout and "--resume                     flag" in out.stdout


def test_resuming_a_results_directory_of_another_campaign_names_the_difference(
    tmp_path: Path,
) -> None:
    (tmp_path / "trials.jsonl").write_text(
        json.dumps({"kind": "header", "experiment": "window", "version": "0", "config": {}}) + "\n"
    )
    out = _run("experiment", "window", "--out", str(tmp_path), "--resume", "--trials", "1")
    assert out.returncode == 2
    assert "cannot resume" in out.stderr and "version: '0' there" in out.stderr


@pytest.mark.parametrize("task", ["eggshell", "mouse_cranial_window"])
def test_config_show_prints_toml_that_resolves_to_the_same_config(task: str) -> None:
    # Unit: one task's default config, printed, read back and resolved again.
    import tomllib

    from biomill_core.config import apply_overrides, resolve
    from biomill_core.recording import resolved_config
    from biomill_core.registry import Registry

    out = _run("config", "show", task, "--set", "controller.feed_mm_s=0.4")
    assert out.returncode == 0, out.stderr
    shown = tomllib.loads(out.stdout)
    assert shown["task"]["name"] == task and shown["controller"]["feed_mm_s"] == 0.4
    registry = Registry.load()
    again = resolved_config(resolve(registry, shown))
    direct = resolved_config(
        resolve(registry, apply_overrides({}, [f"task.name={task}", "controller.feed_mm_s=0.4"]))
    )
    assert again == direct


def test_task_show_builds_the_prior_as_a_run_of_the_task_does() -> None:
    # Unit: one task's constraint. The mouse task's prior carries a population (its
    # calibrated default): D_P as a run sees it, lowered behind Lambda from the atlas's, and
    # the atlas's D as the largest thickness (population_cap "atlas").
    from biomill_core.interfaces import PriorSource
    from biomill_core.registry import Registry
    from biomill_tasks.mouse_cranial_window import MouseCranialWindow, MouseCranialWindowConfig

    shape = "cross_suture_circle"
    out = _run("task", "show", "mouse_cranial_window", "--set", f"shape={shape}", "--json")
    assert out.returncode == 0, out.stderr
    shown = json.loads(out.stdout)
    atlas = Registry.load().get(PriorSource, "mouse_atlas").load()
    d = MouseCranialWindow(MouseCranialWindowConfig(shape=shape)).constraint(atlas)
    assert shown["thickness_mm"]["max"] < d.thickness.depths_mm.max() - 0.1
    assert shown["thickness_max_mm"]["max"] == pytest.approx(d.thickness.depths_mm.max())
