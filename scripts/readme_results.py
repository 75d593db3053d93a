"""Rewrite README.md's generated results table from the committed report commands.

The commands are in ``docs/results.toml``, one entry per experiment. Each entry's results are
a campaign's results directory ``DIR/<name>/trials.jsonl``, the file ``--out`` writes. The
script rewrites only the table between ``<!-- results:begin -->`` and
``<!-- results:end -->``. Each row shows: the command; n and the unit of sampling; success,
damage, incomplete and aborted as k/n with 95 % Clopper-Pearson intervals; the mean
refinements and simulated minutes; the paper's figure; and where the results came from.
An entry with no results shows "not run"::

    .venv/bin/python scripts/readme_results.py --from DIR
    .venv/bin/python scripts/readme_results.py --run DIR [--only NAME] [--workers N] [--resume]

``--run`` first runs each entry's command (or only NAME's) with ``--out DIR/<name>``. It
records the date and the checkout's commit in ``DIR/<name>/provenance.json``. ``--from``
reads the same file if it is there; without it the row says the date and commit were not
recorded. Bad input (an unknown entry, a directory that is not a results directory, a README
without the markers) gives one line and exit status 1.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from biomill_core.errors import InputError
from biomill_plugins.experiments.campaign import RESULTS
from biomill_plugins.experiments.report import PAPER, Results, load, rates
from biomill_plugins.experiments.stats import clopper_pearson

REPO = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
PROVENANCE = "provenance.json"
# The script adds these itself; in the manifest they would change what a row measures or where
# it is written.
RESERVED = ("--out", "--workers", "--resume", "--ray", "--json", "--record-dir")
KEYS = ("name", "argv", "groups", "unit", "pool", "judged", "paper_groups")


@dataclass(frozen=True)
class Entry:
    name: str
    argv: tuple[str, ...]
    groups: tuple[str, ...]
    unit: str
    pool: bool = False
    judged: tuple[str, ...] = ()
    paper_groups: tuple[tuple[str, str], ...] = ()

    @property
    def experiment(self) -> str:
        return self.argv[1]

    def paper(self, group: str) -> Mapping[str, Any] | None:
        return PAPER.get(self.experiment, {}).get(dict(self.paper_groups).get(group, group))


@dataclass(frozen=True)
class Provenance:
    date: str
    commit: str
    dirty: bool | None = None

    def text(self) -> str:
        dirty = " with uncommitted changes" if self.dirty else ""
        return f"{self.date}, {self.commit}{dirty}"


@dataclass(frozen=True)
class Found:
    results: Results
    provenance: Provenance | None


def load_manifest(path: Path) -> tuple[Entry, ...]:
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"cannot read the manifest {str(path)!r}: {exc}") from None
    items = raw.get("entry")
    if not isinstance(items, list) or not items:
        raise InputError(f"{str(path)!r} has no [[entry]] tables")
    entries = [_entry(path, item) for item in items]
    names = [e.name for e in entries]
    if len(set(names)) != len(names):
        raise InputError(f"{str(path)!r}: entry names must be unique, got {', '.join(names)}")
    return tuple(entries)


def _entry(path: Path, item: Any) -> Entry:
    if not isinstance(item, dict):
        raise InputError(f"{str(path)!r}: an entry must be a table, got {item!r}")
    where = f"{str(path)!r}, entry {item.get('name', '?')!r}"
    unknown = sorted(set(item) - set(KEYS))
    if unknown:
        raise InputError(f"{where}: unknown keys {unknown}; valid: {', '.join(KEYS)}")

    def strings(key: str, required: bool = True) -> tuple[str, ...]:
        value = item.get(key, None if required else [])
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise InputError(f"{where}: {key} must be a list of strings")
        return tuple(value)

    name, unit = item.get("name"), item.get("unit")
    if not isinstance(name, str) or not name.isidentifier():
        raise InputError(f"{where}: name must be a word (it names the results directory)")
    if not isinstance(unit, str) or not unit:
        raise InputError(f"{where}: unit must name the unit of sampling")
    argv = strings("argv")
    if len(argv) < 2 or argv[0] != "experiment":
        raise InputError(f"{where}: argv must start with 'experiment', NAME")
    if reserved := [a for a in argv if a in RESERVED]:
        raise InputError(f"{where}: argv may not hold {', '.join(reserved)} (the script's own)")
    pool = item.get("pool", False)
    if not isinstance(pool, bool):
        raise InputError(f"{where}: pool must be true or false")
    paper_groups = item.get("paper_groups", {})
    if not isinstance(paper_groups, dict) or not all(
        isinstance(v, str) for v in paper_groups.values()
    ):
        raise InputError(f"{where}: paper_groups must map groups to PAPER rows")
    entry = Entry(
        name, argv, strings("groups"), unit, pool, strings("judged", False),
        tuple(sorted(paper_groups.items())),
    )  # fmt: skip
    rows = PAPER.get(entry.experiment, {})
    if bad := sorted(v for v in paper_groups.values() if v not in rows):
        valid = ", ".join(rows) or "(none)"
        raise InputError(f"{where}: no paper row {bad} for {entry.experiment}; valid: {valid}")
    return entry


def read(root: Path, entries: Sequence[Entry]) -> dict[str, Found]:
    """The results of each entry that has some under ``root``."""
    if not root.is_dir():
        raise InputError(f"{str(root)!r} is not a directory of results directories")
    if (root / RESULTS).exists():
        raise InputError(
            f"{str(root)!r} is itself one campaign's results; pass its parent, which holds "
            f"one directory per entry ({', '.join(e.name for e in entries)})"
        )
    if not any((root / e.name).exists() for e in entries):
        raise InputError(
            f"{str(root)!r} holds no entry's results directory; expected one of "
            f"{', '.join(e.name for e in entries)}"
        )
    found = {}
    for e in entries:
        d = root / e.name
        if not d.exists():
            continue
        res = load(d)  # an InputError naming the directory when it is not a results dir
        if res.experiment != e.experiment:
            raise InputError(
                f"{str(d)!r} holds a {res.experiment!r} campaign; entry {e.name!r} is "
                f"{e.experiment!r}"
            )
        for rows in res.groups.values():
            for row in rows:
                if not all(
                    isinstance(row.get(k), int | float)
                    for k in ("refinement_iterations", "sim_minutes")
                ):
                    raise InputError(f"{str(d)!r} has a malformed trial row: {str(row)[:120]}")
        found[e.name] = Found(res, _provenance(d))
    return found


def _provenance(d: Path) -> Provenance | None:
    path = d / PROVENANCE
    if not path.exists():
        return None
    try:
        raw = json.loads(path.read_text())
        return Provenance(str(raw["date"]), str(raw["commit"]), raw.get("dirty"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise InputError(f"{str(path)!r} is not a provenance file: {exc!r}") from None


def differences(entry: Entry, config: Mapping[str, Any]) -> list[str]:
    """The options of ``entry``'s command that its results were not run with."""
    out = []
    args = entry.argv[2:]
    opts: dict[str, list[str | bool]] = {}
    i = 0
    while i < len(args):
        flag = i + 1 >= len(args) or args[i + 1].startswith("--")
        opts.setdefault(args[i], []).append(True if flag else args[i + 1])
        i += 1 if flag else 2
    for opt, ours in opts.items():
        key = opt.removeprefix("--").replace("-", "_")
        if key not in config:
            out.append(f"{opt} not among its options")
            continue
        theirs = config[key]
        listed = theirs if isinstance(theirs, list) else [theirs]
        if len(listed) != len(ours) or not all(map(_same, ours, listed)):
            out.append(f"{key} {theirs!r}")
    return out


def _same(ours: str | bool, theirs: Any) -> bool:
    if isinstance(theirs, bool) or isinstance(ours, bool):
        return bool(theirs == (ours is True or ours == "true"))
    if isinstance(theirs, int | float):
        try:
            return float(ours) == float(theirs)
        except ValueError:
            return False
    return str(theirs) == ours


def table(entries: Sequence[Entry], found: Mapping[str, Found]) -> str:
    head = [
        "row", "command", "n (unit)", "success", "damage", "incomplete", "aborted",
        "evaluator", "refinements", "sim min", "paper", "results from",
    ]  # fmt: skip
    lines = [
        "k/n [95 % Clopper-Pearson interval]; the unit of sampling is one trial, as named. "
        "Generated; do not edit.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + " --- |" * len(head),
    ]
    for e in entries:
        command = f"`biomill {' '.join(e.argv)}`"
        for label, rows in _rows(e, found.get(e.name)):
            cells = [f"{e.name}: {label}", command, *_cells(e, rows)]
            cells += [_paper(e, label), _source(e, found.get(e.name)) if rows else ""]
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
            command = "same"
    return "\n".join(lines)


def _rows(e: Entry, got: Found | None) -> list[tuple[str, Sequence[Mapping[str, Any]]]]:
    groups: Mapping[str, Sequence[Mapping[str, Any]]] = got.results.groups if got else {}
    if e.pool:
        every = [r for g in groups.values() for r in g]
        missing = [g for g in e.groups if g not in groups] if every else []
        label = "all groups" + (f" (none of {', '.join(missing)})" if missing else "")
        return [(label, every)]
    extra = [g for g in groups if g not in e.groups]  # shown: results are never hidden
    return [(g, groups.get(g, ())) for g in (*e.groups, *extra)]


def _cells(e: Entry, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    if not rows:
        return ["not run", *[""] * 7]
    n = len(rows)
    r = rates(rows)
    aborted = _k_of_n(r["aborted"][0], n)
    if r["error"][0]:
        aborted += f"; error {_k_of_n(r['error'][0], n)}"
    judged = []
    for key in e.judged:
        k = sum(bool((row.get("evaluation") or {}).get(key)) for row in rows)
        judged.append(f"{key.replace('_', ' ')} {_k_of_n(k, n)}")
    refinements = sum(row["refinement_iterations"] for row in rows) / n
    minutes = sum(row["sim_minutes"] for row in rows) / n
    return [
        f"{n} ({e.unit})",
        *[_k_of_n(r[o][0], n) for o in ("success", "membrane_damage", "incomplete")],
        aborted,
        "; ".join(judged),
        f"{refinements:.2f}",
        f"{minutes:.1f}",
    ]


def _k_of_n(k: int, n: int) -> str:
    lo, hi = clopper_pearson(k, n)
    return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def _paper(e: Entry, group: str) -> str:
    p = e.paper(group)
    if p is None:
        return "not in the paper"
    names = {"success": "success", "membrane_damage": "damage", "incomplete": "incomplete"}
    parts = [f"{v} {p[k]:.0%}" for k, v in names.items() if k in p]
    text = ", ".join(parts) + f" of {p['n']}"
    if "refinement_iterations" in p:
        text += f"; {p['refinement_iterations']} refinements"
    if "sim_minutes" in p:
        text += f"; {p['sim_minutes']} min"
    row = dict(e.paper_groups).get(group, group)
    return text + (f" ({row})" if row != group else "")


def _source(e: Entry, got: Found | None) -> str:
    if got is None:
        return ""
    text = got.provenance.text() if got.provenance else "date and commit not recorded"
    diff = differences(e, got.results.config)
    return text + (f"; run with {', '.join(diff)}, not the command's" if diff else "")


def split(readme: Path) -> tuple[str, str]:
    """The README's text before its begin marker and after its end marker."""
    try:
        text = readme.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {str(readme)!r}: {exc}") from None
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise InputError(f"{str(readme)!r} needs one {BEGIN} line and, after it, one {END}")
    head, rest = text.split(BEGIN)
    return head, rest.split(END)[1]


def rewrite(readme: Path, block: str) -> None:
    head, tail = split(readme)  # read again: the README may have changed during a --run
    readme.write_text(f"{head}{BEGIN}\n{block}\n{END}{tail}")


def run(entry: Entry, root: Path, workers: int | None, resume: bool) -> None:
    """Run ``entry``'s command into ``root/<name>`` and record when and from which commit."""
    exe = Path(sys.executable).parent / "biomill"
    biomill = str(exe) if exe.exists() else shutil.which("biomill")
    if biomill is None:
        raise InputError("no biomill command found: install biomill into this Python")
    out = root / entry.name
    commit = _git("rev-parse", "--short", "HEAD")
    # the README is this script's own output (an earlier entry of the same --run rewrote it)
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no", "--", ":!README.md"))
    argv = [biomill, *entry.argv, "--out", str(out)]
    if workers is not None:
        argv += ["--workers", str(workers)]
    if resume:
        argv.append("--resume")
    print("running:", " ".join(argv[1:]), flush=True)
    if subprocess.run(argv, check=False).returncode != 0:
        raise InputError(f"entry {entry.name!r}: the command failed: {' '.join(argv[1:])}")
    earlier = _provenance(out) if resume else None
    if earlier is not None and earlier.commit != commit:  # a resumed campaign ran on both
        commit = f"{earlier.commit}+{commit}"
        dirty = dirty or bool(earlier.dirty)
    date = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
    record = {"date": date, "commit": commit, "dirty": dirty, "argv": list(entry.argv)}
    (out / PROVENANCE).write_text(json.dumps(record, indent=2) + "\n")


def _git(*args: str) -> str:
    try:
        done = subprocess.run(
            ["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError) as exc:
        raise InputError(f"--run records the commit, but git failed: {exc}") from None
    return done.stdout.strip()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--from", dest="source", type=Path, metavar="DIR", help="read DIR/<entry>/ as it is"
    )
    where.add_argument(
        "--run", type=Path, metavar="DIR", help="run the commands into DIR/<entry>/ first"
    )
    ap.add_argument("--only", help="with --run: run only this entry")
    ap.add_argument("--workers", type=int, help="with --run: passed to every command")
    ap.add_argument("--resume", action="store_true", help="with --run: resume DIR/<entry>/")
    ap.add_argument("--manifest", type=Path, default=REPO / "docs" / "results.toml")
    ap.add_argument("--readme", type=Path, default=REPO / "README.md")
    args = ap.parse_args(argv)
    try:
        if args.source and (args.only or args.workers is not None or args.resume):
            raise InputError("--only, --workers and --resume go with --run")
        entries = load_manifest(args.manifest)
        names = [e.name for e in entries]
        if args.only is not None and args.only not in names:
            raise InputError(f"unknown entry {args.only!r}; valid: {', '.join(names)}")
        if args.workers is not None and args.workers < 0:
            raise InputError(f"--workers must be >= 0 (0 = every core), got {args.workers}")
        split(args.readme)  # a README without the markers fails before hours of trials
        root: Path = args.source or args.run
        if args.run:
            root.mkdir(parents=True, exist_ok=True)
            for e in entries:
                if args.only in (None, e.name):
                    run(e, root, args.workers, args.resume)
        rewrite(args.readme, table(entries, read(root, entries)))
    except InputError as exc:
        print(f"readme_results: {exc}", file=sys.stderr)
        return 1
    print(f"rewrote the results table in {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
