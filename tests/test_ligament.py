"""The ligament under a thinning groove: the plate FEM reference, the world's reduced model
fitted to it, and the ligament's fracture under a probe (issue 18, items 1-3).

Unit of sampling: one probed plate configuration (the FEM grid's cells), or one probe."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from biomill_hardware.material import Workpiece, ligament
from biomill_hardware.material.params import KT_RATIO, Kind

skfem = pytest.importorskip("skfem")

from test_sim_world import circle, flat_truth, rigid  # noqa: E402

from biomill_hardware.material import ligament_fem as fem  # noqa: E402


def test_the_plate_fem_matches_the_clamped_plate_under_a_central_load() -> None:
    # Timoshenko & Woinowsky-Krieger: w = P a^2 / (16 pi D) at the centre of a clamped disk
    case = fem.PlateCase(0.28, 12.0, 0.3, 1.5, inset_mm=1.5)
    k = fem.solve(case, fem.uniform(np.inf), fine_mm=0.02).stiffness_n_mm
    d = 12.0e3 * 0.28**3 / (12 * (1 - 0.3**2))
    a = 1.5 + fem.CLAMP_BEYOND_MM
    assert k == pytest.approx(16 * np.pi * d / a**2, rel=0.03)


def test_the_reduced_support_is_continuous_and_monotone_in_the_ligament() -> None:
    t = np.array([0.0, 0.001, 0.005, 0.01, 0.02, 0.04, 0.08, 0.15, 0.2, 0.275])
    lam = ligament.support_loss(t, 0.275)
    assert lam[0] == 1.0 and lam[-1] == 0.0  # through; unmilled
    assert np.all(np.diff(lam) < 0)
    assert np.max(np.abs(np.diff(lam))) < 0.25  # no step between neighbouring grid values
    load = ligament.breaking_load_n(200.0, 0.8, t[1:], 0.275)
    assert np.all(np.diff(load) > 0)  # thinner ligaments break under less force


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mouse", "egg"])
def test_the_reduced_model_follows_the_fem(kind: Kind) -> None:
    # Every remaining ligament of the grid within 20 %, the ends exact, monotone in t; the
    # grooves through along part of the contour within 35 % (measured worst 32 %: a ray
    # model of plate support cannot hold every such case, docs/sim-world.md).
    case0 = fem.PLATES[kind]
    fine = 0.015  # coarser than the 10 um reference mesh: half the time
    case = replace(case0, foundation_n_mm3=fem.foundation_for(case0, KT_RATIO[0], fine_mm=fine))
    k0 = fem.solve(case, fem.uniform(np.inf), fine_mm=fine).stiffness_n_mm

    def errors(profiles: list[fem.LigamentProfile]) -> tuple[list[float], list[float]]:
        ref = [fem.solve(case, p, fine_mm=fine).stiffness_n_mm / k0 for p in profiles]
        red = [fem.reduced_ratio(case, p, kind)[0] for p in profiles]
        return red, [r / f - 1.0 for r, f in zip(red, ref, strict=True)]

    uni, uni_err = errors([fem.uniform(t) for t in fem.T_GRID_MM])
    assert max(map(abs, uni_err)) < 0.20
    assert uni[0] == pytest.approx(1.0) and uni[-1] == pytest.approx(KT_RATIO[0])  # the ends
    assert all(a > b for a, b in itertools.pairwise(uni))  # monotone in t
    _, part_err = errors([fem.partly_through(t, a, c) for t, a, c in fem.PARTIAL[:-1]])
    assert max(map(abs, part_err)) < 0.35


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mouse", "egg"])
def test_the_bridges_stress_follows_the_fem(kind: Kind) -> None:
    # The peak stress in a flap's bridges (fem.BRIDGE_TABLE) within a factor of 2.5 of the
    # FEM's, rms log error under 0.45 (measured: mouse worst +112 %, egg +51 %; the fit over
    # all 102 rows: rms 0.35, worst +167 %, docs/sim-world.md).
    case = replace(fem.PLATES[kind], foundation_n_mm3=fem.FOUNDATION_N_MM3[kind])
    logs = []
    for t, width, centres in fem.BRIDGE_TABLE:
        prof = fem.bridges(t, width, centres)
        ref = fem.solve(case, prof).peak_stress_mpa_per_n
        red = fem.reduced_peak_stress(fem.bridge_terms(case, prof, kind, t))
        logs.append(np.log(red / ref))
    assert max(map(abs, logs)) < np.log(2.5)
    assert float(np.sqrt(np.mean(np.square(logs)))) < 0.45


def test_a_thin_ligament_breaks_under_the_probe_and_the_flap_comes_loose() -> None:
    # A 2.5 mm circle milled to 15 um above the through tolerance (egg: 20 um) all round:
    # the flap is held, stiffly enough to be felt, by a ligament that a probe's newton or
    # so breaks. The force-displacement curve drops mid-stroke; the broken ligament counts
    # as through afterwards.
    from test_sim_world import mill_circle

    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.32 - 0.02 - 0.015)
    assert not wp.detachable(circle(2.5))[0]
    xy = np.array([-1.7, 0.0])  # 0.8 mm inside the groove
    load = wp.breaking_load_n(xy)
    assert 0.05 < load < 5.0
    before = wp.support_loss(xy)
    assert 0.3 < before < 0.95  # a thin ligament: partly supported, not loose
    through0 = int(wp.through_mask().sum())
    forces = []
    for d_um in range(1, 30):
        forces.append(float(np.linalg.norm(wp.probe(np.array([*xy, 0.5 - d_um * 1e-3]), 0.5))))
    drops = [k for k in range(1, len(forces)) if forces[k] < forces[k - 1]]
    assert drops, "the force never fell"
    assert max(forces[: drops[0]]) > load * 0.9
    ev = wp.evaluate(circle(2.5))
    assert ev.ligament_breaks >= 1 and not ev.membrane_damage
    assert wp.support_loss(xy) > before
    assert wp.through_mask().sum() > through0


def test_a_probe_below_the_breaking_load_leaves_the_ligament_whole() -> None:
    from test_sim_world import mill_circle

    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.32 - 0.02 - 0.08)  # 80 um of ligament
    xy = np.array([-1.7, 0.0])
    assert wp.breaking_load_n(xy) > 2.0
    for d_um in range(1, 4):
        wp.probe(np.array([*xy, 0.5 - d_um * 1e-3]), 0.5)
    assert wp.evaluate(circle(2.5)).ligament_breaks == 0


def _press(wp: Workpiece, xy: np.ndarray, up_to_n: float) -> float:
    """Press the spindle-off burr down at ``xy`` until it pushes ``up_to_n``; the force."""
    f = 0.0
    for d_um in range(1, 200):
        f = float(np.linalg.norm(wp.probe(np.array([*xy, 0.5 - d_um * 1e-3]), 0.5)))
        if f >= up_to_n:
            break
    return f


@pytest.mark.parametrize("bridge_deg", [0.0, 60.0])
def test_a_bridge_breaks_under_a_press_that_the_whole_ring_bears(bridge_deg: float) -> None:
    # 40 um of ligament all round bears a 1.5 N press 0.8 mm inside it (breaking load ~6 N);
    # the same ligament left only as a 60 degree bridge beside the probe, the rest milled
    # through, takes the load the ring shared (the plate FEM: ~4-5x the stress per newton,
    # docs/sim-world.md): the same press breaks it, and the flap comes loose.
    from test_sim_world import mill_circle

    wp = rigid(Workpiece(flat_truth(0.32)))
    mill_circle(wp, 2.5, 0.32 - 0.02 - 0.04)
    if bridge_deg:
        mill_circle(wp, 2.5, 0.32 + 0.01, gap_deg=bridge_deg)  # through but for the bridge
    a = np.radians(bridge_deg / 2)
    xy = 1.7 * np.array([np.cos(a), np.sin(a)])  # 0.8 mm inside the bridge's middle
    before = wp.support_loss(xy)
    assert not wp.detachable(circle(2.5))[0]
    assert _press(wp, xy, 1.5) >= 1.5
    ev = wp.evaluate(circle(2.5))
    if bridge_deg:
        assert ev.ligament_breaks >= 1 and wp.support_loss(xy) > before and ev.detachable
    else:
        assert ev.ligament_breaks == 0 and wp.support_loss(xy) == before and not ev.detachable


def test_sim_ligament_prints_the_issues_schema(monkeypatch: pytest.MonkeyPatch) -> None:
    # The FEM replaced by a stand-in plate whose stiffness falls with t (the schema and the
    # reduced side are under test here; the FEM itself in the slow test above).
    def fake_solve(case: fem.PlateCase, profile: fem.LigamentProfile, **_: object) -> fem.FemResult:
        t = float(profile(np.zeros(1))[0])
        return fem.FemResult(100.0 if not np.isfinite(t) else 100.0 * max(t, 0.0) / 0.3, 0.0)

    monkeypatch.setattr(fem, "solve", fake_solve)
    monkeypatch.setattr(fem, "foundation_for", lambda *a, **k: 1.0)
    out = fem.ligament_table("mouse")
    assert set(out) >= {"intact_stiffness_n_mm", "rows"}
    rows = out["rows"]
    assert isinstance(rows, list) and len(rows) == len(fem.T_GRID_MM)
    for row in rows:
        assert set(row) == {"t_um", "stiffness_n_mm", "breaking_load_n", "fem_stiffness_n_mm"}
    assert rows[0]["t_um"] is None and rows[0]["breaking_load_n"] is None  # intact
    assert rows[-1]["breaking_load_n"] is None  # through: nothing left to break
    loads = [r["breaking_load_n"] for r in rows[1:-1]]
    assert all(a > b for a, b in itertools.pairwise(loads))
    held = out["bridges"]
    assert isinstance(held, list) and len(held) == len(fem.BRIDGE_TABLE)
    for row in held:
        assert set(row) == {
            "t_um",
            "width_deg",
            "centres_deg",
            "breaking_load_n",
            "fem_breaking_load_n",
        }
        assert row["breaking_load_n"] is not None and 0.0 < row["breaking_load_n"] < 5.0
