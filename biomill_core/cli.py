"""The ``biomill`` command line. User mistakes print one line and exit 2; no tracebacks."""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click
import numpy as np
import tomli_w

from biomill_core import __version__, api, recording
from biomill_core import runs as run_catalogue
from biomill_core.config import (
    RunConfig,
    _parse_value,
    apply_overrides,
    parse_params,
    read_config,
    resolve,
)
from biomill_core.errors import BiomillError, ConfigError, UsageError
from biomill_core.interfaces import Experiment, PriorSource, Task
from biomill_core.registry import Registry
from biomill_core.runloop import run_procedure
from biomill_core.runs import new_run_path, runs_dir


def _registry() -> Registry:
    return api.registry()


def _emit(obj: Any) -> None:
    click.echo(json.dumps(obj, indent=2, default=_json_default))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="biomill")
def cli() -> None:
    """biomill: autonomous precision milling of biological structures."""


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def plugins(as_json: bool) -> None:
    """List every registered component: kind, name, distribution, description."""
    rows = [
        {
            "kind": e.kind_name,
            "name": e.spec.name,
            "distribution": e.distribution,
            "plugin": e.plugin,
            "description": e.spec.description,
        }
        for e in _registry().entries()
    ]
    if as_json:
        _emit(rows)
        return
    for r in rows:
        click.echo(f"{r['kind']:<14} {r['name']:<24} {r['distribution']:<16} {r['description']}")


@cli.command()
@click.argument("task")
@click.option("--shape", help="The task's window shape (sets task.shape).")
@click.option("--backend", help="Backend name (sets backend.name); default mujoco.")
@click.option(
    "--rig", type=click.Path(dir_okay=False), help="A real rig's rig.toml (backend real)."
)
@click.option("--seed", type=int, help="Specimen seed.")
@click.option("--record", type=click.Path(dir_okay=False), help="Write a Rerun .rrd here.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --record file.")
@click.option(
    "--live",
    is_flag=True,
    help="Stream to a Rerun viewer (spawned) while the run goes on; also recorded to --record, "
    "or to a new file in the runs directory.",
)
@click.option("--config", "config_file", type=click.Path(dir_okay=False), help="TOML run config.")
@click.option("--set", "sets", multiple=True, metavar="ROLE.PARAM=VALUE", help="Override a value.")
@click.option("--json", "as_json", is_flag=True, help="Print the run's result as JSON.")
def run(
    task: str,
    shape: str | None,
    backend: str | None,
    rig: str | None,
    seed: int | None,
    record: str | None,
    overwrite: bool,
    live: bool,
    config_file: str | None,
    sets: tuple[str, ...],
    as_json: bool,
) -> None:
    """Run one autonomous procedure of TASK."""
    raw: dict[str, Any] = read_config(Path(config_file)) if config_file else {}
    overrides = []
    if backend is not None or rig is not None:
        overrides.append(f"backend.name={backend or 'real'}")
    if rig is not None:
        overrides.append(f"backend.rig={json.dumps(rig)}")
    if live and record is None:
        record = str(new_run_path(task, seed or 0))
    if record is not None and live:
        overrides.append("recorder.live=true")
    cfg = api.configure(
        task,
        *overrides,
        *sets,
        seed=seed,
        shape=shape,
        config=raw,
        record=record,
        overwrite=overwrite,
    )
    report = api.run(cfg, progress=True)
    result = {
        "config": resolved_config(cfg),
        "task": cfg.task.name,
        "shape": getattr(cfg.task.config, "shape", None),
        "seed": cfg.seed,
        "components": {role: c.name for role, c in cfg.components.items()},
        "outcome": report.outcome,
        "fault": report.fault,
        "evaluation": report.evaluation,
        "refinement_iterations": report.refinement_iterations,
        # sigma_g's input: the registration's inlier RMSE with the calibration's RMS residual
        "geometric_error_mm": None if report.plan is None else report.plan.geometric_error_mm,
        "states": [s.value for s in report.states],
        "sim_seconds": report.sim_seconds,
        "wall_seconds": report.wall_seconds,
        "interrupted": None
        if report.interrupted is None
        else signal.Signals(report.interrupted).name,
        "safe_state": report.safe_state,
        "stage_times": {
            t.stage: {"wall_s": t.wall_s, "cpu_s": t.cpu_s} for t in report.stage_times
        },
    }
    if as_json:
        _emit(result)
    else:
        for k, v in result.items():
            click.echo(f"{k:<22} {v}")
    if report.interrupted is not None:
        raise SystemExit(128 + report.interrupted)  # the shell's convention for a signal
    if report.fault:
        raise SystemExit(1)


DEMOS: dict[str, tuple[str, tuple[str, ...]]] = {
    "eggshell": (
        "eggshell window r = 3 mm",
        ("task.name=eggshell", "task.shape=circle", "task.radius_mm=3.0"),
    ),
    "cochleostomy": ("cochleostomy drilled to the endosteum", ("task.name=cochleostomy",)),
}
"""What ``biomill demo --task`` runs: a title and the run's overrides."""


@cli.command()
@click.option("--seed", type=int, default=0, show_default=True, help="Specimen seed.")
@click.option(
    "--record",
    type=click.Path(dir_okay=False),
    help="Where the Rerun recording goes (default: a new file in the runs directory, "
    "$BIOMILL_RUNS).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the run's result as JSON.")
@click.option(
    "--task",
    type=click.Choice(sorted(DEMOS)),
    default="eggshell",
    show_default=True,
    help="Which procedure.",
)
def demo(seed: int, record: str | None, as_json: bool, task: str) -> None:
    """The main job: one eggshell window (r = 3 mm), autonomously, recorded to Rerun
    (``--task cochleostomy``: a cochleostomy drilled to the endosteum)."""
    registry = _registry()
    if record is None:
        record = str(new_run_path(task, seed))
    cfg = _demo_config(registry, seed, record, task)
    if not as_json:
        click.echo(f"biomill demo: {DEMOS[task][0]} on simulated specimen {seed}")
        for role, choice in cfg.components.items():
            click.echo(f"  {role:<14} {choice.name}")
    report = api.run(cfg, progress=True)
    states = [s.value for s in report.states]
    result = {
        "outcome": report.outcome,
        "fault": report.fault,
        "states": states,
        "refinement_iterations": report.refinement_iterations,
        "sim_minutes": report.sim_seconds / 60.0,
        "wall_seconds": report.wall_seconds,
        "evaluation": report.evaluation,
        "recording": str(Path(record).resolve()),
    }
    if as_json:
        _emit(result)
    else:
        click.echo(f"outcome: {result['outcome']}" + (f" ({report.fault})" if report.fault else ""))
        click.echo(f"states: {' -> '.join(states)}")
        click.echo(f"refinement iterations: {report.refinement_iterations}")
        click.echo(f"simulated {report.sim_seconds / 60.0:.1f} min in {report.wall_seconds:.0f} s")
        click.echo(f"recording: {result['recording']}  (view it with: biomill view {record})")
    # The demo's job is to run and record one procedure; its outcome, good or bad, is the
    # report above (``biomill run`` exits 1 on a fault, for scripts). A signal still exits
    # as a signal does.
    if report.interrupted is not None:
        raise SystemExit(128 + report.interrupted)


def _demo_config(registry: Registry, seed: int, record: str, task: str = "eggshell") -> RunConfig:
    overrides = [
        *DEMOS[task][1],
        f"seed={seed}",
        "recorder.name=rerun",
        f"recorder.path={json.dumps(record)}",
        "recorder.overwrite=true",  # the demo's recording is its own output, remade each time
    ]
    return resolve(registry, apply_overrides({}, overrides))


@cli.command(
    context_settings={"ignore_unknown_options": True, "allow_extra_args": True},
    add_help_option=False,
)
@click.argument("name", required=False)
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("-h", "--help", "show_help", is_flag=True, help="Show NAME's options and exit.")
@click.pass_context
def experiment(ctx: click.Context, name: str | None, as_json: bool, show_help: bool) -> None:
    """Run experiment NAME; its options are the fields of its config (``biomill experiment
    NAME --help`` lists them)."""
    registry = _registry()
    names = registry.names(Experiment)
    if show_help and name is None:
        click.echo(ctx.get_help())
        click.echo(f"\nExperiments: {', '.join(names) or '(none installed)'}")
        return
    if name is None:
        raise UsageError(f"name an experiment; valid: {', '.join(names) or '(none installed)'}")
    spec = registry.spec(Experiment, name)
    if show_help:
        click.echo(f"Usage: biomill experiment {name} [OPTIONS]\n\n  {spec.description}\n")
        click.echo("Options:")
        click.echo(options_help(spec.config))
        click.echo(f"  {'--json':<28} print the result as JSON")
        return
    config = parse_cli_options(spec.config, ctx.args, f"experiment {name!r}")
    exp = registry.get(Experiment, name, config)
    result = exp.run(registry)
    click.echo(
        json.dumps(result, indent=2, default=_json_default) if as_json else exp.report(result)
    )


@cli.group()
def runs() -> None:
    """Recorded runs."""


@runs.command("list")
@click.argument("files", nargs=-1, type=click.Path())
@click.option(
    "--dir", "directory", type=click.Path(), help="Where to look (default $BIOMILL_RUNS)."
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def runs_list(files: tuple[str, ...], directory: str | None, as_json: bool) -> None:
    """The recordings in the runs directory (or FILES), newest first, from their own
    properties: task, seed, components, outcome, date, duration."""
    if files:  # named files must each be readable recordings
        rows = [run_catalogue.entry(Path(f)).row() for f in files]
    else:
        found = run_catalogue.catalogue(Path(directory) if directory else runs_dir())
        rows = [e.row() if e is not None else {"path": str(p), "error": err} for e, err, p in found]
    if as_json:
        _emit(rows)
        return
    for r in rows:
        if "error" in r:
            click.echo(f"{r['path']}  (unreadable: {r['error']})")
            continue
        dur = "" if r["sim_seconds"] is None else f"{r['sim_seconds'] / 60.0:.1f} sim min"
        state = r["outcome"] if r["finished"] else "unfinished"
        click.echo(
            f"{r['started'] or '?':<26} {r['task'] or '?':<22} seed {r['seed']!s:<5} "
            f"{state:<16} {dur:<14} {r['path']}"
        )


@cli.command()
@click.argument("run_name", metavar="RUN")
@click.option("--web", is_flag=True, help="Serve the web viewer on 127.0.0.1 and print its URL.")
@click.option("--port", type=int, default=0, help="The web viewer's port (default: a free one).")
def view(run_name: str, web: bool, port: int) -> None:
    """Open recording RUN (a path, or a name in the runs directory) in the Rerun viewer."""
    path = run_catalogue.resolve_run(run_name)
    run_catalogue.check_recording(path)
    if not web:
        raise SystemExit(run_catalogue.view_native(path))
    web_port = port or run_catalogue.free_port()
    grpc_port = run_catalogue.free_port()
    proc = run_catalogue.serve_web(path, web_port, grpc_port)
    click.echo(run_catalogue.web_url(web_port, grpc_port), err=False)
    click.echo("serving on 127.0.0.1 until Ctrl-C", err=True)
    try:
        raise SystemExit(proc.wait())
    except KeyboardInterrupt:
        proc.terminate()
        proc.wait()


resolved_config = recording.resolved_config


def parse_cli_options(config_type: type[Any], args: Sequence[str], where: str) -> Any:
    """``--trials 20 --registrar a --registrar b --fast`` against a config dataclass."""
    fields = {f.name: f for f in dataclasses.fields(config_type)}
    hints = typing.get_type_hints(config_type)
    values: dict[str, Any] = {}
    i = 0
    while i < len(args):
        arg = args[i]
        if not arg.startswith("--"):
            raise UsageError(f"{where}: unexpected argument {arg!r}")
        key = arg[2:].replace("-", "_")
        if key not in fields:
            valid = ", ".join("--" + f.replace("_", "-") for f in fields) or "(none)"
            raise UsageError(f"{where}: unknown option {arg}; valid: {valid}, --json")
        hint = hints[key]
        if hint is bool:
            values[key] = True
            i += 1
            continue
        if i + 1 >= len(args):
            raise UsageError(f"{where}: option {arg} needs a value")
        text = args[i + 1]
        value = text if _wants_str(hint) else _parse_value(text)
        if typing.get_origin(hint) is tuple:
            values.setdefault(key, []).append(value)
        else:
            values[key] = value
        i += 2
    return parse_params(config_type, values, where)


def options_help(config_type: type[Any]) -> str:
    """One line per config field: its option, type and default (tuples repeat the option)."""
    hints = typing.get_type_hints(config_type)
    lines = []
    for f in dataclasses.fields(config_type):
        hint = hints[f.name]
        default: Any = f.default if f.default is not dataclasses.MISSING else None
        opt = "--" + f.name.replace("_", "-")
        if hint is bool:
            lines.append(f"  {opt:<28} flag")
            continue
        if typing.get_origin(hint) is tuple:
            inner = typing.get_args(hint)[0]
            kind = f"{getattr(inner, '__name__', inner)}, repeatable"
            shown = " ".join(map(str, default or ())) or "(none)"
        else:
            kind = getattr(hint, "__name__", str(hint))
            shown = repr(default) if isinstance(default, str) else str(default)
        lines.append(f"  {opt:<28} {kind} (default {shown})")
    return "\n".join(lines)


def _wants_str(hint: Any) -> bool:
    if hint is str:
        return True
    args = typing.get_args(hint)
    return typing.get_origin(hint) is tuple and bool(args) and args[0] is str


@cli.group()
def task() -> None:
    """Inspect tasks."""


@task.command("show")
@click.argument("name")
@click.option("--set", "sets", multiple=True, metavar="PARAM=VALUE", help="A task parameter.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def task_show(name: str, sets: tuple[str, ...], as_json: bool) -> None:
    """Load TASK's prior and build its constraint T = {P, D_P}; print a summary."""
    registry = _registry()
    spec = registry.spec(Task, name)
    params = apply_overrides({}, [f"task.{s}" for s in sets]).get("task", {})
    the_task = registry.get(Task, name, parse_params(spec.config, params, f"task {name!r}"))
    prior_name = the_task.default_components().get("prior")
    if prior_name is None:
        raise ConfigError(f"task {name!r} names no default prior")
    # the prior as a run of this task configures it (its calibrated defaults included)
    prior_spec = registry.spec(PriorSource, prior_name)
    prior_params = dict(the_task.component_defaults().get("prior", {}))
    prior_config = parse_params(prior_spec.config, prior_params, f"prior {prior_name!r}")
    anatomy = registry.get(PriorSource, prior_name, prior_config).load()
    t = the_task.constraint(anatomy)
    d = t.thickness.depths_mm
    summary: dict[str, Any] = {
        "task": name,
        "prior": prior_name,
        "points": len(t.contour),
        "closed": t.contour.closed,
        "thickness_mm": {"min": float(d.min()), "mean": float(d.mean()), "max": float(d.max())},
        "regions": {k: len(v) for k, v in t.regions.items()},
    }
    if t.thickness_max is not None:
        top = t.thickness_max.depths_mm
        summary["thickness_max_mm"] = {
            "min": float(top.min()),
            "mean": float(top.mean()),
            "max": float(top.max()),
        }
    if as_json:
        _emit(summary)
    else:
        for k, v in summary.items():
            click.echo(f"{k:<14} {v}")


@cli.group()
def config() -> None:
    """Inspect run configs."""


@config.command("show")
@click.argument("task_name", metavar="TASK")
@click.option("--set", "sets", multiple=True, metavar="ROLE.PARAM=VALUE", help="Override a value.")
def config_show(task_name: str, sets: tuple[str, ...]) -> None:
    """Print TASK's resolved default config as TOML, which ``run --config`` reads back.
    TOML has no null: a parameter whose value is None is left out (it takes its default)."""
    registry = _registry()
    cfg = resolve(registry, apply_overrides({}, [f"task.name={task_name}", *sets]))
    click.echo(tomli_w.dumps(_without_none(resolved_config(cfg))), nl=False)


def _without_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, tuple | list):
        return [_without_none(v) for v in value]
    return value


@cli.group()
def prior() -> None:
    """Build and inspect anatomical priors."""


@prior.command("build")
@click.argument("name")
@click.option("--set", "sets", multiple=True, metavar="PARAM=VALUE", help="A prior parameter.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def prior_build(name: str, sets: tuple[str, ...], as_json: bool) -> None:
    """Build prior NAME into the cache (if needed) and print its summary."""
    registry = _registry()
    spec = registry.spec(PriorSource, name)
    params = apply_overrides({}, [f"prior.{s}" for s in sets]).get("prior", {})
    source = registry.get(PriorSource, name, parse_params(spec.config, params, f"prior {name!r}"))
    summary = source.summary(source.load())
    if as_json:
        _emit(summary)
    else:
        for k, v in summary.items():
            click.echo(f"{k:<18} {v}")


@cli.command()
@click.argument("directory", type=click.Path(path_type=Path))
@click.option(
    "--out", type=click.Path(dir_okay=False, path_type=Path), help="Default: DIR/report.html."
)
def report(directory: Path, out: Path | None) -> None:
    """An HTML report (rates with intervals, distributions, trials) of a results DIRECTORY."""
    from biomill_plugins.experiments.report import render

    click.echo(str(render(directory, out)))


@cli.group()
def bench() -> None:
    """Benchmarks that print figures (speed lives here, not in tests)."""


@bench.command("sim")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def bench_sim(as_json: bool) -> None:
    """Simulation speed: realtime factor, removal throughput, render time."""
    from biomill_hardware.mujoco.bench import bench_sim as run_bench

    _show(run_bench(), as_json)


@bench.command("e2e")
@click.option("--seed", type=int, default=0, show_default=True, help="Specimen seed.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def bench_e2e(seed: int, as_json: bool) -> None:
    """Where the demo's time goes: wall and CPU time of each stage of one eggshell window."""
    import tempfile

    from biomill_plugins.recorders.timed import timed

    registry = _registry()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _demo_config(registry, seed, str(Path(tmp) / "demo.rrd"))
        components = api.components(cfg)
        recorder, spent = timed(components.recorder)
        report = run_procedure(dataclasses.replace(components, recorder=recorder), cfg.seed)
    total_wall = sum(t.wall_s for t in report.stage_times)
    total_cpu = sum(t.cpu_s for t in report.stage_times)
    stages = {
        t.stage: {
            "wall_s": round(t.wall_s, 3),
            "cpu_s": round(t.cpu_s, 3),
            "wall_share": round(t.wall_s / total_wall, 4) if total_wall else 0.0,
        }
        for t in report.stage_times
    }
    _show(
        {
            "outcome": report.outcome,
            "sim_minutes": round(report.sim_seconds / 60.0, 3),
            "wall_s": round(total_wall, 3),
            "cpu_s": round(total_cpu, 3),
            "stages": stages,
            # inside the stages above: the recorder's own calls (encoding, writing)
            "recording": {"wall_s": round(spent.wall_s, 3), "cpu_s": round(spent.cpu_s, 3)},
        },
        as_json,
    )


@bench.command("trajectory")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def bench_trajectory(as_json: bool) -> None:
    """Planning time: a 3 mm circle with 4 layers and a 4 mm square, both planners."""
    from biomill_plugins.trajectory.bench import bench_trajectory as run_bench

    _show(run_bench(), as_json)


@cli.group()
def sim() -> None:
    """The simulated world."""


@sim.command("stats")
@click.option(
    "--task",
    "kind",
    type=click.Choice(["eggshell", "mouse", "cochlea"]),
    required=True,
    help="Which specimens to sample.",
)
@click.option("--n", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def sim_stats(kind: str, n: int, seed: int, as_json: bool) -> None:
    """Ground-truth statistics of N specimens, to check against the literature."""
    from biomill_hardware.stats import sim_stats as run_stats

    specimens: dict[str, typing.Literal["egg", "mouse", "cochlea"]] = {
        "eggshell": "egg",
        "mouse": "mouse",
        "cochlea": "cochlea",
    }
    _show(run_stats(specimens[kind], n, seed), as_json)


@sim.command("ligament")
@click.option("--kind", type=click.Choice(["mouse", "egg"]), default="mouse", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
def sim_ligament(kind: str, as_json: bool) -> None:
    """Probe stiffness and breaking load under a thinning groove: the world's reduced model
    beside the plate finite-element reference it is fitted to (needs scikit-fem: biomill[dev])."""
    from biomill_hardware.material.ligament_fem import ligament_table

    _show(ligament_table("mouse" if kind == "mouse" else "egg"), as_json)


@cli.group()
def rig() -> None:
    """A real rig (docs/hardware.md)."""


@rig.command("check")
@click.argument("rig_file", metavar="RIG_TOML", type=click.Path(dir_okay=False))
def rig_check(rig_file: str) -> None:
    """Walk through each device: connect, read, tare, jog 0.1 mm, spindle pulse."""
    from biomill_hardware.real.check import check_rig

    if not check_rig(Path(rig_file), click.echo):
        raise SystemExit(1)


@rig.command("calibrate-camera")
@click.argument("rig_file", metavar="RIG_TOML", type=click.Path(dir_okay=False))
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="FileStorage YAML.")
@click.option("--pairs", type=click.IntRange(8, 200), default=20, show_default=True)
@click.option("--interval-s", type=click.FloatRange(0.0, 60.0), default=2.0, show_default=True)
@click.option("--cols", type=click.IntRange(3, 50), default=9, show_default=True)
@click.option("--rows", type=click.IntRange(3, 50), default=6, show_default=True)
@click.option("--square-mm", type=click.FloatRange(0.01, 100.0), default=2.0, show_default=True)
def rig_calibrate_camera(
    rig_file: str, out: str, pairs: int, interval_s: float, cols: int, rows: int, square_mm: float
) -> None:
    """The checkerboard stereo calibration on the rig's camera (move the board between
    pairs); the rig file's [camera] calibration then names OUT."""
    from biomill_hardware.real.calibrate import Board, calibrate_camera
    from biomill_hardware.real.rig_file import load_rig

    camera = load_rig(Path(rig_file)).drivers["camera"].config
    calibrate_camera(camera, Path(out), Board(cols, rows, square_mm), pairs, interval_s, click.echo)


def _show(result: Any, as_json: bool) -> None:
    if as_json:
        _emit(result)
        return
    for k, v in result.items():
        click.echo(f"{k:<26} {json.dumps(v, default=_json_default)}")


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point: one line on stderr for every user mistake, exit 2 for usage errors."""
    try:
        rv = cli.main(args=list(argv) if argv is not None else None, standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.UsageError as exc:
        _fail(exc.format_message(), 2)
    except UsageError as exc:
        _fail(str(exc), 2)
    except BiomillError as exc:
        _fail(str(exc), 1)
    except click.Abort:
        _fail("aborted", 130)
    except KeyboardInterrupt:
        _fail("interrupted", 130)
    sys.exit(rv if isinstance(rv, int) else 0)


def _fail(message: str, code: int) -> typing.NoReturn:
    click.echo(f"biomill: error: {' '.join(message.split())}", err=True)
    sys.exit(code)


__all__ = ["cli", "main"]
