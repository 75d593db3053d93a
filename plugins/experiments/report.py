"""``biomill report DIR``: one HTML page from a campaign's results directory.

Reads ``DIR/trials.jsonl`` (the campaign's header and one row per finished trial, so a
campaign still running or killed can be reported), groups trials by their key's first part
(the controller, or the window shape), and draws with matplotlib: outcome rates with 95 %
Clopper-Pearson intervals (unit: the trial), refinement and time distributions, the
deepest overcut per trial, and the paper's figures beside ours where the paper has them.
Figures are embedded, so the page is one self-contained file.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from biomill_core.errors import InputError
from biomill_plugins.experiments.campaign import RESULTS
from biomill_plugins.experiments.stats import clopper_pearson

RATES = ("success", "membrane_damage", "incomplete", "aborted", "error")

# The paper's figures (Table V, Experiment IV: rates, mean refinement iterations, execution
# minutes; Experiment V's text), by experiment and group.
PAPER: dict[str, dict[str, dict[str, Any]]] = {
    "window": {
        "open_loop": {
            "n": 20,
            "success": 0.25,
            "membrane_damage": 0.30,
            "incomplete": 0.45,
            "sim_minutes": 16.5,
        },
        "state_adaptive": {
            "n": 20,
            "success": 1.0,
            "membrane_damage": 0.0,
            "incomplete": 0.0,
            "refinement_iterations": 2.95,
            "sim_minutes": 23.8,
        },
    },
    "cranial": {"all shapes": {"n": 15, "success": 1.0, "membrane_damage": 0.0}},
}


@dataclass(frozen=True)
class Results:
    experiment: str
    version: str
    config: Mapping[str, Any]
    groups: Mapping[str, Sequence[Mapping[str, Any]]]
    """Trial rows by group, in the order the campaign finished them."""


def load(directory: Path) -> Results:
    """The campaign in ``directory``; anything else is one ``InputError`` naming it."""
    path = directory / RESULTS
    if not path.is_file():
        raise InputError(f"{str(directory)!r} holds no {RESULTS}: not a results directory")
    try:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{str(path)!r} is not a results file: {exc}") from None
    if not rows or not isinstance(rows[0], dict) or rows[0].get("kind") != "header":
        raise InputError(f"{str(path)!r} has no campaign header; not a results file")
    trials = [r for r in rows[1:] if isinstance(r, dict) and r.get("kind") == "trial"]
    if not trials:
        raise InputError(f"{str(path)!r} holds no finished trial yet")
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for row in trials:
        if not isinstance(row.get("key"), str) or row.get("outcome") not in RATES:
            raise InputError(f"{str(path)!r} has a malformed trial row: {str(row)[:120]}")
        groups.setdefault(row["key"].split("/")[0], []).append(row)
    head = rows[0]
    return Results(
        str(head.get("experiment", "?")), str(head.get("version", "?")), head["config"], groups
    )


def rates(rows: Sequence[Mapping[str, Any]]) -> dict[str, tuple[int, float, float, float]]:
    """Per outcome: count, rate and its 95 % Clopper-Pearson interval over the trials."""
    n = len(rows)
    out = {}
    for o in RATES:
        k = sum(r["outcome"] == o for r in rows)
        lo, hi = clopper_pearson(k, n)
        out[o] = (k, k / n, lo, hi)
    return out


def render(directory: Path, out: Path | None = None) -> Path:
    """Write the report (default ``DIR/report.html``) and return its path."""
    res = load(directory)
    figures = [_rates_figure(res), _distribution_figure(res)]
    overcut = _overcut_figure(res)
    if overcut:
        figures.append(overcut)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>biomill report: {html.escape(res.experiment)}</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}img{max-width:100%}"
        "</style></head><body>",
        f"<h1>Experiment {html.escape(res.experiment)}</h1>",
        f"<p>biomill {html.escape(res.version)}, results in {html.escape(str(directory))}. "
        "Intervals: 95 % Clopper-Pearson; the unit of sampling is the trial (one specimen "
        "seed or scan).</p>",
        _summary_table(res),
        *[
            f"<h2>{html.escape(title)}</h2><img alt='{html.escape(title)}' src='{src}'>"
            for title, src in figures
        ],
        "<h2>Trials</h2>",
        _trial_table(res),
        "<h2>Configuration</h2><pre>",
        html.escape(json.dumps(res.config, indent=2)),
        "</pre></body></html>",
    ]
    target = out if out is not None else directory / "report.html"
    try:
        target.write_text("\n".join(parts))
    except OSError as exc:
        raise InputError(f"cannot write the report {str(target)!r}: {exc}") from None
    return target


def _summary_table(res: Results) -> str:
    head = "".join(f"<th>{o.replace('_', ' ')}</th>" for o in RATES[:4])
    lines = [f"<table><tr><th>group</th><th>n</th>{head}<th>refinements</th><th>sim min</th></tr>"]
    paper = PAPER.get(res.experiment, {})
    for g, rows in res.groups.items():
        r = rates(rows)
        cells = "".join(
            f"<td>{r[o][1]:.0%} [{r[o][2]:.0%}, {r[o][3]:.0%}] ({r[o][0]})</td>" for o in RATES[:4]
        )
        iters = sum(x["refinement_iterations"] for x in rows) / len(rows)
        minutes = sum(x["sim_minutes"] for x in rows) / len(rows)
        lines.append(
            f"<tr><td>{html.escape(g)}</td><td>{len(rows)}</td>{cells}"
            f"<td>{iters:.2f}</td><td>{minutes:.1f}</td></tr>"
        )
    for g, p in paper.items():
        cells = "".join(f"<td>{p[o]:.0%}</td>" if o in p else "<td>n/a</td>" for o in RATES[:4])
        lines.append(
            f"<tr><td>paper: {html.escape(g)}</td><td>{p['n']}</td>{cells}<td></td><td></td></tr>"
        )
    lines.append("</table>")
    return "\n".join(lines)


def _trial_table(res: Results) -> str:
    lines = [
        "<table><tr><th>key</th><th>seed</th><th>outcome</th><th>refinements</th>"
        "<th>sim min</th><th>max overcut (um)</th><th>fault</th></tr>"
    ]
    for rows in res.groups.values():
        for r in rows:
            ev = r.get("evaluation") or {}
            over = ev.get("max_overcut_mm")
            over_s = f"{1e3 * over:.1f}" if isinstance(over, (int, float)) else ""
            lines.append(
                f"<tr><td>{html.escape(r['key'])}</td><td>{r['seed']}</td>"
                f"<td>{html.escape(r['outcome'])}</td><td>{r['refinement_iterations']}</td>"
                f"<td>{r['sim_minutes']:.1f}</td><td>{over_s}</td>"
                f"<td>{html.escape(str(r.get('fault') or ''))}</td></tr>"
            )
    lines.append("</table>")
    return "\n".join(lines)


def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only: no display here or on a lab's server
    import matplotlib.pyplot as plt

    return plt


def _rates_figure(res: Results) -> tuple[str, str]:
    plt = _pyplot()
    shown = RATES[:3]
    names = list(res.groups)
    paper = PAPER.get(res.experiment, {})
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(names), 3.2))
    width = 0.8 / len(shown)
    per_group = {g: rates(res.groups[g]) for g in names}  # once, not once per outcome
    for j, o in enumerate(shown):
        xs, ys, lo, hi = [], [], [], []
        for i, g in enumerate(names):
            _, rate, a, b = per_group[g][o]
            xs.append(i + (j - 1) * width)
            ys.append(rate)
            lo.append(rate - a)
            hi.append(b - rate)
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=o.replace("_", " "))
        for i, g in enumerate(names):
            if o in paper.get(g, {}):
                ax.plot(i + (j - 1) * width, paper[g][o], "k_", markersize=14, mew=2)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("rate (95 % CI)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("Outcomes per group (black bars: the paper)", fontsize=9)
    return "Outcome rates", _png(fig)


def _distribution_figure(res: Results) -> tuple[str, str]:
    plt = _pyplot()
    names = list(res.groups)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    a.boxplot([[r["refinement_iterations"] for r in res.groups[g]] for g in names])
    a.set_xticks(range(1, len(names) + 1), names)
    a.set_ylabel("refinement iterations")
    b.boxplot([[r["sim_minutes"] for r in res.groups[g]] for g in names])
    b.set_xticks(range(1, len(names) + 1), names)
    b.set_ylabel("simulated minutes")
    return "Refinements and time per trial", _png(fig)


def _overcut_figure(res: Results) -> tuple[str, str] | None:
    plt = _pyplot()
    names = list(res.groups)
    values = [
        [
            1e3 * ev["max_overcut_mm"]
            for r in res.groups[g]
            if isinstance(ev := (r.get("evaluation") or {}), dict)
            and isinstance(ev.get("max_overcut_mm"), (int, float))
        ]
        for g in names
    ]
    if not any(values):
        return None
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(names), 3.2))
    for i, v in enumerate(values):
        ax.plot([i] * len(v), v, "o", alpha=0.6)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("deepest cut past the inner surface (um)")
    return "Deepest overcut per trial", _png(fig)
