"""The cochleostomy's drilling mechanics (hardware/material/drilling.py) and one drilled run."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace
from typing import cast

import numpy as np
import pytest

from biomill_core.context import ControlContext
from biomill_core.frames import R
from biomill_core.geometry import Points
from biomill_core.interfaces import Rig
from biomill_core.registry import Registry
from biomill_core.values import MillingSample, Wrench
from biomill_hardware.material import ligament
from biomill_hardware.material.drilling import DrillingWorkpiece
from biomill_hardware.material.params import draw_material
from biomill_hardware.specimens.common import flat_plate
from biomill_plugins.controllers.drill import FeedWatch, drill_to
from biomill_plugins.perception.breakthrough import ForceBreakthrough, ForceBreakthroughConfig

R_MM, T_MM, DT_S = 0.5, 0.3, 0.01


@pytest.fixture(scope="module")
def registry() -> Registry:
    return Registry.load()


def plate(strength_mpa: float = 200.0) -> DrillingWorkpiece:
    m = draw_material("cochlea", np.random.default_rng(0), T_MM, 5.0)
    m = replace(m, strength_mpa=strength_mpa, pressure_cv=1e-6)
    return DrillingWorkpiece(flat_plate("cochlea", 1.5, T_MM, m), m, control_dt_s=DT_S)


def plunge(wp: DrillingWorkpiece, feed_mm_s: float, depth_mm: float) -> list[tuple[float, ...]]:
    """A rigidly held burr fed straight down; per period (thrust, torque, cap, breaks)."""
    z = R_MM + 0.005
    out = []
    while z - R_MM > -depth_mm:
        p0, z = np.array([0.0, 0.0, z]), z - feed_mm_s * DT_S
        cut = wp.mill(p0, np.array([0.0, 0.0, z]), R_MM, True)
        t = wp.cap_state(np.zeros(2))[2]
        out.append((float(cut.force_n[2]), float(getattr(cut, "torque_nmm", 0.0)), t, wp._breaks))
    return out


def test_thrust_rises_with_feed_and_the_cap_breaks_before_it_is_milled_through() -> None:
    slow = plunge(plate(), 0.05, 0.05)
    fast = plunge(plate(), 0.2, 0.05)
    # thrust ~ feed^0.5 at the same depth
    assert fast[-1][0] / slow[-1][0] == pytest.approx(2.0, rel=0.05)
    assert slow[-1][1] > 0.0  # the spindle's load
    rows = plunge(plate(), 0.1, 0.35)
    broke = next(i for i, r in enumerate(rows) if r[3] > 0)
    f_peak = max(r[0] for r in rows[:broke])
    t_before = rows[broke - 1][2]
    assert 0.0 < t_before < 0.1  # a thin cap, not yet milled to the tolerance, gives way
    # at the thrust the reduced ligament mechanics break it at (the disc clamped at r)
    wp = plate()
    f_break = float(ligament.breaking_load_n(200.0, R_MM, t_before, T_MM - 0.005))
    assert rows[broke][0] == pytest.approx(f_break, rel=0.15)
    assert f_peak < 1.5 * f_break
    # then thrust and torque collapse: the transient a sensor sees
    assert rows[broke + 5][0] < 0.1 * f_peak and rows[broke + 5][1] < 0.1 * rows[broke - 1][1]
    assert wp.cap_stiffness(np.zeros(2)) > 0.0


def test_drilling_on_past_the_break_cuts_the_endosteum_and_a_held_burr_does_not() -> None:
    wp = plate()
    rows = plunge(wp, 0.1, 0.35)  # 50 um past the inner surface
    ev = wp.evaluate(np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]))
    assert ev.outcome == "membrane_damage" and ev.max_overcut_mm > 0.03
    first = next(i for i, r in enumerate(rows) if r[3] > 0)
    wp = plate()  # the same plunge, stopped at the period the cap broke
    plunge(wp, 0.1, -(R_MM + 0.005 - R_MM - 0.1 * DT_S * (first + 1)))
    ev = wp.evaluate(np.zeros((4, 2)) + 0.1 * np.eye(4, 2))
    assert ev.outcome == "success" and ev.exposed_mm >= 0.5 and not ev.membrane_damage


def test_the_cap_softens_as_it_thins_and_a_still_burr_can_break_it() -> None:
    wp = plate()
    k = []
    for floor in (-0.1, -0.2, -0.27, -0.29):
        wp.carve(np.hypot(*np.meshgrid(wp._x, wp._y)) < 0.4, floor)
        k.append(wp.cap_stiffness(np.zeros(2)))
    assert k == sorted(k, reverse=True) and k[-1] < 0.6 * k[0]
    # pressing a 5 um cap still: the probe's force stays below its breaking load or breaks it
    load = wp.cap_breaking_load(np.zeros(2), R_MM)
    forces = [wp.probe(np.array([0.0, 0.0, -0.29 + R_MM - d]), R_MM)[2] for d in (1e-4, 1e-3, 1e-2)]
    assert forces[0] < load and wp._breaks == 1 and forces[-1] == 0.0


class _Stream:
    """An F/T stream whose readings arrive one per call of ``tick``."""

    def __init__(self, thrust_n: list[float]) -> None:
        self.all = [
            Wrench(np.array([0.0, 0.0, -f]), np.array([0.0, 0.0, 0.5 * f]), 0.01 * (i + 1))
            for i, f in enumerate(thrust_n)
        ]
        self.n = 0

    def stream(self, since_s: float) -> list[Wrench]:
        return [w for w in self.all[: self.n] if w.time_s > since_s + 1e-12]


def test_the_feed_watch_stops_a_layer_in_the_period_the_thrust_and_torque_collapse() -> None:
    from test_controller import _plan

    ft = _Stream([0.3] * 20 + [0.0] * 10)
    rig = cast(Rig, SimpleNamespace(force_torque=ft))
    context = ControlContext(_plan())
    context.passes = 1  # the layer before ended its feed at the same thrust
    context.milling.extend(MillingSample(0, 1, w) for w in _Stream([0.3] * 20).all)
    watch = FeedWatch(context, rig, ForceBreakthrough(ForceBreakthroughConfig()), 0.554)
    stop = watch.begin(0.0)
    fired = []
    for _ in range(30):
        ft.n += 1
        fired.append(stop())
    first = fired.index(True)
    # the 5-reading moving average has fallen 55 % three readings into the collapse
    assert not any(fired[:first]) and first == 22
    assert len(watch.through(1.0)) == 30 and all(s.pass_index == 2 for s in watch.samples)


class _LaggingArm:
    """The command moves at the feed; the measured tip trails it by ``lag`` mm along the feed,
    as the burr does under thrust."""

    def __init__(self, clock: SimpleNamespace, lag: float) -> None:
        self.clock, self.lag = clock, lag
        self.command, self.direction = np.zeros(3), np.array([0.0, 0.0, -1.0])

    def tip(self) -> Points[R]:
        return Points(R, (self.command - self.lag * self.direction)[None])

    def follow(self, path: Points[R], speed_mm_s: float, *_: object) -> None:
        step = path.xyz[-1] - self.command
        self.clock.t += float(np.linalg.norm(step)) / speed_mm_s
        self.command = path.xyz[-1].copy()


def test_a_feed_that_runs_to_its_end_is_not_short_however_far_the_tip_lags() -> None:
    # Unit: one unwatched 5 um feed. Timed from the lagging tip, 3 um of lag read as a stop.
    clock = SimpleNamespace(t=0.0)
    arm = _LaggingArm(clock, 0.003)
    rig = SimpleNamespace(arm=arm, spindle=SimpleNamespace(set_running=lambda on: None))
    rig.now_s = lambda: clock.t
    end = np.array([0.0, 0.0, -0.005])
    t0, t1, short = drill_to(cast(Rig, rig), end, 0.0025, 5.0, origin=np.zeros(3))
    assert short == pytest.approx(0.0, abs=1e-12) and t1 - t0 == pytest.approx(2.0)
    _, _, short_from_tip = drill_to(cast(Rig, rig), 2 * end, 0.0025, 5.0)
    assert short_from_tip == pytest.approx(0.003)


@pytest.mark.slow
def test_a_drilled_cochleostomy_end_to_end(registry: Registry) -> None:
    from biomill_plugins.experiments.trials import run_trial

    sets = ("task.name=cochleostomy", "recorder.name=null", "calibrator.name=oracle_calibrator")
    trial = run_trial(registry, sets, 3002)  # a development seed (~20 s of drilling)
    assert trial.fault is None and trial.states[-1] == "S_term"
    assert trial.refinement_iterations >= 2 and trial.evaluation is not None
    ev = trial.evaluation
    assert ev["outcome"] == trial.outcome
    assert (ev["exposed_mm"] >= 0.5) == ev["detachable"]
