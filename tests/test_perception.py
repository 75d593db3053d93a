"""Gamma_i, Gamma_trans and sigma_b against hand-computed values; contact confirmation."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from biomill_core.errors import HardwareFault, InputError
from biomill_core.frames import R, Tool
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.interfaces import Arm, ForceTorqueSensor, Rig, Spindle, StereoCamera
from biomill_core.values import MillingSample, ProbeResponse, TipTrace, Wrench
from biomill_plugins.perception.breakthrough import ForceBreakthrough, ForceBreakthroughConfig
from biomill_plugins.perception.stiffness import (
    AbsoluteConfig,
    AbsoluteStiffnessVote,
    ReferenceStiffness,
    RelativeConfig,
    RelativeStiffness,
)
from biomill_plugins.probing import ContactSettings, SteppingArm, approach, probe

from doubles import FakeRig

UP = Directions(R, [[0.0, 0.0, 1.0]])


def _response(
    k_start: float, k_end: float, knee: float = 0.05, d_m: float = 0.1, index: int = 7
) -> ProbeResponse:
    d = np.linspace(0.0, d_m, 51)
    f = np.where(d <= knee, k_start * d, k_start * knee + k_end * (d - knee))
    return ProbeResponse(Points(R, [[0.0, 0.0, 0.0]]), UP, d, f, path_index=index)


def test_relative_stiffness_matches_hand_computation() -> None:
    # Intact: K_end = K_start -> Gamma 0. Through: 20 -> 5 N/mm -> Gamma = 1 - 5/20 = 0.75.
    probes = [_response(20.0, 20.0, index=3), _response(20.0, 5.0), _response(8.0, 2.0, index=9)]
    est = RelativeStiffness(RelativeConfig(window=0.3, sigma_f=0.02)).estimate(probes, [])
    np.testing.assert_allclose(est.gamma_i, [0.0, 0.75, 0.75], atol=1e-9)
    assert est.gamma_trans == pytest.approx(0.5)
    # sigma_b = sqrt(((0-0.5)^2 + 2 (0.75-0.5)^2) / 2 + 0.02^2) = sqrt(0.1875 + 0.0004)
    assert est.sigma_b == pytest.approx(np.sqrt(0.1875 + 0.0004))
    assert est.path_indices.tolist() == [3, 7, 9]


def test_each_location_is_judged_by_its_latest_response() -> None:
    # location 7 was intact, then through; location 3 intact: Gamma (0, 0.75)
    history = [_response(20.0, 20.0), _response(20.0, 20.0, index=3), _response(20.0, 5.0)]
    est = RelativeStiffness(RelativeConfig()).estimate(history, [])
    assert est.path_indices.tolist() == [3, 7]
    np.testing.assert_allclose(est.gamma_i, [0.0, 0.75], atol=1e-9)


def test_reference_stiffness_matches_hand_computation() -> None:
    # First probes: K_end 20, 24, 16 (median 20). Later: location 1 at 5 -> 1 - 5/20 = 0.75,
    # location 2 at 30 -> clipped to 0; location 0 keeps its first response -> 0.
    first = [_response(20.0, k, index=i) for i, k in enumerate((20.0, 24.0, 16.0))]
    later = [_response(20.0, 5.0, index=1), _response(20.0, 30.0, index=2)]
    est = ReferenceStiffness(RelativeConfig(window=0.3, sigma_f=0.02)).estimate(first + later, [])
    assert est.path_indices.tolist() == [0, 1, 2]
    np.testing.assert_allclose(est.gamma_i, [0.0, 0.75, 0.0], atol=1e-9)
    assert est.gamma_trans == pytest.approx(0.25)
    # sigma_b = sqrt((0.25^2 + 0.5^2 + 0.25^2) / 2 + 0.02^2)
    assert est.sigma_b == pytest.approx(np.sqrt(0.1875 + 0.0004))
    # a knee early in the probe does not matter: only K_end is compared
    knee_first = [_response(200.0, 5.0, knee=0.002, index=1)]
    est = ReferenceStiffness(RelativeConfig()).estimate(first + knee_first, [])
    assert est.gamma_i[1] == pytest.approx(0.75)


def test_relative_index_is_clipped() -> None:
    stiffening = _response(5.0, 20.0)  # sensor noise or a stiffer layer: 1 - 4 < 0
    assert RelativeStiffness(RelativeConfig()).estimate([stiffening], []).gamma_i[0] == 0.0


def test_absolute_vote_is_strict_and_depends_on_absolute_stiffness() -> None:
    vote = AbsoluteStiffnessVote(AbsoluteConfig(threshold_n_per_mm=5.0))
    soft_intact = _response(3.0, 3.0, index=8)  # an intact but soft specimen reads penetrated
    est = vote.estimate([_response(20.0, 2.0), soft_intact], [])
    assert est.gamma_i.tolist() == [1.0, 1.0]
    assert est.gamma_trans == 1.0
    est = vote.estimate([_response(20.0, 2.0), _response(20.0, 20.0, index=8)], [])
    assert est.gamma_trans == 0.0  # one intact probe vetoes detachability


class SpringRig(FakeRig):
    """A plane z = 0 of stiffness k under a vertical drill; a scripted force spike."""

    def __init__(self, k: float = 20.0, spike_at_z: float | None = None) -> None:
        super().__init__()
        self.k, self.spike_at_z, self.r = k, spike_at_z, 0.5
        self._arm._tip = np.array([0.0, 0.0, 5.0])
        original = self._arm.follow

        def follow(path: Points[R], speed: float, max_force_n: float = np.inf) -> None:
            d = float(np.linalg.norm(path.xyz[-1] - self._arm._tip))
            original(path, speed)
            self.t += max(d / speed, 0.002)

        self._arm.follow = follow  # type: ignore[method-assign]
        self._ft.read = self._read  # type: ignore[method-assign]

    def _read(self) -> Wrench:
        z = self._arm._tip[2]
        f_z = self.k * max(0.0, self.r - z)
        if self.spike_at_z is not None and abs(z - self.spike_at_z) < 1e-4:
            f_z += 1.0  # one sample of electrical noise
            self.spike_at_z = None
        rot = np.diag([1.0, -1.0, -1.0])  # {Tool} z points down
        return Wrench(rot.T @ np.array([0.0, 0.0, f_z]), np.zeros(3), self.t)


def test_contact_is_confirmed_over_an_interval_not_by_a_spike() -> None:
    settings = ContactSettings(threshold_n=0.05, confirm_s=0.02, step_mm=0.002, max_force_n=2.0)
    rig = SpringRig(k=20.0, spike_at_z=0.6)  # spike 0.1 mm before the real surface
    contact = approach(rig, Points(R, [[0.0, 0.0, 0.0]]), UP, 0.2, 0.5, settings)
    # True contact: burr centre at z = 0.5 + 0.05 / 20 (the threshold's indentation).
    assert contact.burr_centre.xyz[0, 2] == pytest.approx(0.5 - 0.0025, abs=0.0021)
    assert contact.surface_point.xyz[0, 2] == pytest.approx(-0.0025, abs=0.0021)
    assert contact.travel_mm == pytest.approx(0.2 + 0.0025, abs=0.0021)


def test_fine_pass_finds_the_contact_to_the_fine_step() -> None:
    # Coarse 10 um steps put the contact up to 10 um past the surface; the fine pass backs
    # off and finds it again to within its 0.4 um step (plus the threshold's 2.5 um).
    coarse = ContactSettings(step_mm=0.01, max_force_n=2.0)
    fine = ContactSettings(step_mm=0.01, max_force_n=2.0, fine_step_mm=0.0004)
    truth = 0.2 + 0.05 / 20.0  # travel at which the force first exceeds the threshold
    c_coarse = approach(SpringRig(k=20.0), Points(R, [[0.0, 0.0, 0.0]]), UP, 0.2, 0.5, coarse)
    c_fine = approach(SpringRig(k=20.0), Points(R, [[0.0, 0.0, 0.0]]), UP, 0.2, 0.5, fine)
    assert c_coarse.travel_mm - truth > 0.005  # the coarse pass overshoots by most of a step
    assert 0.0 <= c_fine.travel_mm - truth <= 0.0004 + 1e-9


def test_fine_step_must_not_exceed_the_coarse_step() -> None:
    with pytest.raises(ValueError, match="fine_step_mm"):
        ContactSettings(step_mm=0.001, fine_step_mm=0.002)


def test_probe_records_force_against_displacement_and_backs_off() -> None:
    settings = ContactSettings(step_mm=0.002)
    rig = SpringRig(k=20.0)
    contact = approach(rig, Points(R, [[0.0, 0.0, 0.0]]), UP, 0.2, 0.5, settings)
    resp = probe(rig, contact, UP, 0.03, path_index=3, settings=settings)
    slope = np.polyfit(resp.displacement_mm, resp.force_n, 1)[0]
    assert slope == pytest.approx(20.0, rel=0.01)
    assert resp.displacement_mm.max() == pytest.approx(0.03)
    assert rig.arm.tip().xyz[0, 2] > contact.burr_centre.xyz[0, 2]


class _StepwiseArm(Arm):
    """The MuJoCo arm without its guarded run: probing drives it step by step."""

    def __init__(self, arm: Arm) -> None:
        self._arm = arm

    def tip(self) -> Points[R]:
        return self._arm.tip()

    def pose(self) -> Transform[Tool, R]:
        return self._arm.pose()

    def follow(
        self,
        path: Points[R],
        speed_mm_s: float,
        max_force_n: float = np.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        self._arm.follow(path, speed_mm_s, max_force_n)

    def retract(self) -> None:
        self._arm.retract()

    def stream(self, since_s: float) -> TipTrace:
        return self._arm.stream(since_s)


class _StepwiseRig(Rig):
    def __init__(self, rig: Rig) -> None:
        self._rig, self._arm = rig, _StepwiseArm(rig.arm)

    @property
    def arm(self) -> Arm:
        return self._arm

    @property
    def force_torque(self) -> ForceTorqueSensor:
        return self._rig.force_torque

    @property
    def camera(self) -> StereoCamera:
        return self._rig.camera

    @property
    def spindle(self) -> Spindle:
        return self._rig.spindle

    def now_s(self) -> float:
        return self._rig.now_s()

    def close(self) -> None:
        self._rig.close()


def _contact_work(rig: Rig, site: np.ndarray, up: Directions[R]) -> list[Any]:
    """A coarse-then-fine contact, a full probe, one stopped at its force limit, and an
    approach that finds no surface: what each returns, then the rig's clock and tip."""
    contact = ContactSettings(step_mm=0.002, fine_step_mm=0.0004)
    out: list[Any] = []
    c = approach(rig, Points(R, site[None]), up, 0.2, 0.5, contact)
    out += [c.travel_mm, c.force_n, c.burr_centre.xyz]
    for limit in (1.0, 0.3):
        resp = probe(rig, c, up, 0.008, 0, ContactSettings(step_mm=0.0004, max_force_n=limit))
        out += [resp.displacement_mm, resp.force_n]
    with pytest.raises(HardwareFault, match="no contact"):
        approach(rig, Points(R, (site + 0.2 * up.uvw[0])[None]), up, 0.03, 0.5, contact)
    return [*out, rig.now_s(), rig.arm.tip().xyz]


def test_the_guarded_run_is_the_stepwise_contact_and_probe_bit_for_bit() -> None:
    """The MuJoCo arm's ``step_through`` (one call per run of steps) against ``follow`` and
    ``read`` per step, on twin rigs of one seed: the same contacts, probe responses (force
    against displacement, an early stop at the force limit included), failed approach,
    clock and tip, to the last bit."""
    from biomill_hardware.mujoco.backend import MujocoConfig, MujocoRig
    from biomill_hardware.specimens import make_specimen

    truth = make_specimen("egg", 0)
    iy, ix = np.array(truth.outer_z_mm.shape) // 2
    x, y = truth.grid.axes()
    m = truth.pose.matrix
    site = m[:3, :3] @ np.array([x[ix], y[iy], truth.outer_z_mm[iy, ix]]) + m[:3, 3]
    up = Directions(R, (m[:3, :3] @ np.array([0.0, 0.0, 1.0]))[None])
    guarded = MujocoRig(MujocoConfig(), truth, 0, microscope=False)
    stepwise = _StepwiseRig(MujocoRig(MujocoConfig(), truth, 0, microscope=False))
    assert isinstance(guarded.arm, SteppingArm) and not isinstance(stepwise.arm, SteppingArm)
    a, b = _contact_work(guarded, site, up), _contact_work(stepwise, site, up)
    assert len(a[3]) == 21 and 1 < len(a[5]) < 21  # the full probe and the stopped one
    for got, want in zip(a, b, strict=True):
        assert np.array_equal(got, want)


def test_approach_refuses_a_spinning_burr_and_missing_surface() -> None:
    rig = SpringRig()
    rig.spindle.set_running(True)
    with pytest.raises(HardwareFault, match="spindle running"):
        approach(rig, Points(R, [[0.0, 0.0, 0.0]]), UP, 0.2, 0.5, ContactSettings())
    rig = SpringRig()
    with pytest.raises(HardwareFault, match="no contact"):
        approach(rig, Points(R, [[0.0, 0.0, 1.0]]), UP, 0.2, 0.5, ContactSettings())


def test_pose_is_used_for_the_force_direction() -> None:
    pose = SpringRig().arm.pose()
    assert isinstance(pose, Transform) and pose.source is Tool


# ---------------------------------------------------------------- passive: force breakthrough


def _samples(passes: list[tuple[list[float], list[float]]]) -> list[MillingSample]:
    """(thrust N, torque N mm) series of one location's drilling passes -> samples; pressing
    reads -f_z in {Tool}, the spindle's load m_z."""
    out = []
    for k, (fs, ts) in enumerate(passes):
        for j, (f, t) in enumerate(zip(fs, ts, strict=True)):
            w = Wrench(np.array([0.0, 0.0, -f]), np.array([0.0, 0.0, t]), k + 0.01 * j)
            out.append(MillingSample(0, k, w))
    return out


def test_force_breakthrough_by_hand() -> None:
    perc = ForceBreakthrough(ForceBreakthroughConfig(drop_full=0.5, smooth_samples=1))
    assert not perc.needs_probes
    rising = ([0.0, 0.4, 0.8, 0.8], [0.0, 0.1, 0.2, 0.2])

    def gamma(last: tuple[list[float], list[float]]) -> float:
        return perc.estimate([], _samples([rising, last])).gamma_trans

    # thrust and torque collapse together: a full breakthrough
    assert gamma(([0.8, 0.8, 0.1, 0.0], [0.2, 0.2, 0.02, 0.0])) == pytest.approx(1.0)
    # thrust falls by a quarter with the torque: half of drop_full
    assert gamma(([0.8, 0.8, 0.6, 0.6], [0.2, 0.2, 0.15, 0.15])) == pytest.approx(0.5)
    # thrust alone falls (a softer stretch of bone, torque holding): no evidence
    assert gamma(([0.8, 0.8, 0.1, 0.1], [0.2, 0.2, 0.2, 0.2])) == pytest.approx(0.0)
    # nothing engages after a pass that ended engaged: the cap broke between the passes
    assert gamma(([0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])) == pytest.approx(1.0)
    # a first pass that only rises
    assert perc.estimate([], _samples([rising])).gamma_trans == pytest.approx(0.0)


def test_force_breakthrough_reads_a_break_under_a_low_refinement_thrust() -> None:
    # Unit: one pair of passes, the thrust of calibration seed 2050 (0.046 N, ended at it).
    perc = ForceBreakthrough(ForceBreakthroughConfig())
    low = ([0.046] * 20, [0.02] * 20)
    broke = ([0.046] * 5 + [0.0] * 15, [0.02] * 5 + [0.0] * 15)
    assert perc.estimate([], _samples([low, broke])).gamma_trans == pytest.approx(1.0)
    assert perc.estimate([], _samples([low, low])).gamma_trans == pytest.approx(0.0)


def test_force_breakthrough_needs_milling_samples() -> None:
    with pytest.raises(InputError, match="while milling"):
        ForceBreakthrough(ForceBreakthroughConfig()).estimate([], [])
    with pytest.raises(ValueError, match="drop_full"):
        ForceBreakthroughConfig(drop_full=0.0)
