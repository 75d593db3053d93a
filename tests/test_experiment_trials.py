"""The window (Table V) and cranial (Experiment V) experiments' bookkeeping and JSON schemas,
with the procedure itself replaced by a recorder of what would run (the procedures are
covered by the controller and run-loop tests; a full trial takes minutes)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pytest

from biomill_core.errors import InputError
from biomill_core.registry import Registry
from biomill_plugins.experiments import cranial, trials, window
from biomill_plugins.experiments.trials import Trial

RATE_KEYS = {
    "success_rate",
    "membrane_damage_rate",
    "incomplete_rate",
    "refinement_iterations_mean",
    "sim_minutes_mean",
    "trials",
}


class Recorder:
    """Stands in for ``run_trial``: remembers each call, fails the seeds it is told to."""

    def __init__(self, damage_seeds: Sequence[int] = ()) -> None:
        self.calls: list[tuple[tuple[str, ...], int]] = []
        self.groups: list[list[tuple[str, ...]]] = []
        self.damage = set(damage_seeds)

    def __call__(self, registry: Registry, overrides: Sequence[str], seed: int) -> Trial:
        self.calls.append((tuple(overrides), seed))
        outcome = "membrane_damage" if seed in self.damage else "success"
        return Trial(seed, outcome, 2, 10.0, 1.0, None, ("S_open", "S_term"))

    def shared(
        self, registry: Registry, variants: Sequence[Sequence[str]], seed: int
    ) -> list[Trial]:
        """Stands in for ``run_shared``: each variant as a call, the group remembered."""
        self.groups.append([tuple(o) for o in variants])
        return [self(registry, o, seed) for o in variants]


def test_window_runs_every_controller_on_the_same_specimens(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rec = Recorder(damage_seeds=[1])
    monkeypatch.setattr(trials, "run_trial", rec)
    monkeypatch.setattr(trials, "run_shared", rec.shared)
    cfg = window.WindowConfig(trials=3, shape_trials=2, workers=1)
    out: dict[str, Any] = dict(window.Window(cfg).run(Registry.load()))
    assert set(out["controllers"]) == {"open_loop", "state_adaptive"}
    for summary in out["controllers"].values():
        assert set(summary) >= RATE_KEYS
        assert summary["trials"] == 3
        assert summary["success_rate"] == pytest.approx(2 / 3)
        assert summary["membrane_damage_rate"] == pytest.approx(1 / 3)
    seeds = {
        name: [
            s for o, s in rec.calls if f"controller.name={name}" in o and "task.shape=circle" in o
        ]
        for name in cfg.controller
    }
    assert seeds["open_loop"] == seeds["state_adaptive"] == [0, 1, 2]
    # each egg's two controllers share its stages before control; the shapes run alone
    assert len(rec.groups) == 3
    for group in rec.groups:
        assert sorted(o[-1] for o in group) == [
            f"controller.name={n}" for n in sorted(cfg.controller)
        ]
    assert set(out["shapes"]) == {"square", "triangle"}
    assert all(set(s) >= RATE_KEYS for s in out["shapes"].values())
    assert "3 " in window.Window(cfg).report(out)


def test_cranial_runs_every_geometry_on_each_scan(monkeypatch: pytest.MonkeyPatch) -> None:
    rec = Recorder()
    monkeypatch.setattr(trials, "run_trial", rec)
    cfg = cranial.CranialConfig(scans=2, workers=1)
    out: dict[str, Any] = dict(cranial.Cranial(cfg).run(Registry.load()))
    assert out["targets"] == 2 and len(out["scans"]) == 2
    assert set(out["geometries"]) == set(cranial.GEOMETRIES)
    for g, summary in out["geometries"].items():
        assert set(summary) >= RATE_KEYS and summary["trials"] == 2
        assert set(summary["per_scan"]) == set(out["scans"])
        runs = [o for o, _ in rec.calls if f"task.shape={g}" in o]
        assert sorted(o[-1] for o in runs) == sorted(f"backend.scan={n}" for n in out["scans"])
    assert len(rec.calls) == 2 * len(cranial.GEOMETRIES)


def test_cranial_runs_the_named_scans_with_seeds_by_their_name_order(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rec = Recorder()
    monkeypatch.setattr(trials, "run_trial", rec)
    cfg = cranial.CranialConfig(
        scan=("C57BL_10J_", "C57BL6_J_"), geometry=("circle",), seed=4000, workers=1
    )
    out: dict[str, Any] = dict(cranial.Cranial(cfg).run(Registry.load()))
    assert out["scans"] == ["C57BL6_J_", "C57BL_10J_"]
    assert sorted((o[-1], s) for o, s in rec.calls) == [
        ("backend.scan=C57BL6_J_", 4000),
        ("backend.scan=C57BL_10J_", 4001),
    ]


def test_cranial_names_the_valid_scans_for_an_unknown_one(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trials, "run_trial", Recorder())
    cfg = cranial.CranialConfig(scan=("C57BL6_J_", "NOPE"), workers=1)
    with pytest.raises(InputError, match=r"scan NOPE is not in .*; valid: A_J_, B6AF1_J_"):
        cranial.Cranial(cfg).run(Registry.load())
    with pytest.raises(ValueError, match="keeps only the first 1 of the 2 scans named"):
        cranial.CranialConfig(scan=("A_J_", "B6AF1_J_"), scans=1)


def test_cranial_leaves_each_scan_out_of_the_priors_population(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Unit: the trial. A scan the population names is milled with the population less
    # itself; the others with the whole of it.
    rec = Recorder()
    monkeypatch.setattr(trials, "run_trial", rec)
    sets = ('prior.population=["CAST_EIJ_", "C57BL6_J_", "FVB_NJ_"]',)
    cfg = cranial.CranialConfig(
        scan=("C57BL6_J_", "C57BL_10J_"), geometry=("circle",), workers=1, sets=sets
    )
    cranial.Cranial(cfg).run(Registry.load())
    by_scan = {o[-1]: o for o, _ in rec.calls}
    own = by_scan["backend.scan=C57BL6_J_"]
    assert 'prior.population=["CAST_EIJ_", "FVB_NJ_"]' in own
    assert own.index('prior.population=["CAST_EIJ_", "FVB_NJ_"]') > own.index(sets[0])
    other = by_scan["backend.scan=C57BL_10J_"]
    assert [o for o in other if o.startswith("prior.population")] == [sets[0]]


def test_cranial_rejects_an_unknown_geometry() -> None:
    with pytest.raises(ValueError, match="valid: circle, obround"):
        cranial.CranialConfig(geometry=("hexagon",))


def test_a_trial_is_re_scored_at_another_dura_tolerance() -> None:
    # Unit: one trial. The controller never sees the tolerance, so the run is the same and
    # only the verdict on its deepest cut moves.
    ev = {"max_overcut_mm": 0.012, "probe_damage_events": 0, "detachable": True}
    t = Trial(1, "success", 3, 10.0, 1.0, None, ("S_open", "S_term"), ev)
    assert t.outcome_at(0.015) == "success" and t.outcome_at(0.030) == "success"
    assert t.outcome_at(0.010) == "membrane_damage" and t.outcome_at(0.005) == "membrane_damage"
    torn = Trial(2, "membrane_damage", 3, 10.0, 1.0, None, (), {**ev, "probe_damage_events": 1})
    assert torn.outcome_at(0.030) == "membrane_damage"  # a probe tear is no cut depth
    faulted = Trial(3, "aborted", 3, 10.0, 1.0, "safe stop", (), {**ev, "detachable": False})
    assert faulted.outcome_at(0.030) == "aborted"
    shallow = Trial(4, "incomplete", 3, 10.0, 1.0, None, (), {**ev, "detachable": False})
    assert shallow.outcome_at(0.030) == "incomplete"
