"""An evaluator's tracer: one state-adaptive run, every milling pass against the hidden truth.

For development seeds only (it reads the specimen's truth, which no plugin may). After each
pass it records, per path point, the bone left under the groove (the shallowest top minus the
inner surface within ``--radius`` of the point; negative: milled past the inner surface by
that much), the controller's depth and flags, and the deepest reach past the inner surface
so far. Prints one line per pass, then the points of the pass that first cut past the
tolerance.

    python scripts/trace_trial.py mouse_cranial_window --seed 5002 \
        --set task.shape=cross_suture_circle --set backend.scan=DBA_1J_ \
        --set backend.targets_dir=DIR --out trace.jsonl
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from biomill_core import api
from biomill_core.context import ControlContext
from biomill_core.interfaces import Rig
from biomill_hardware.material.workpiece import Workpiece
from biomill_hardware.mujoco.backend import _engine_of
from biomill_plugins.controllers import state_adaptive as sa


def left_under_path(rig: Rig, ctx: ControlContext, radius_mm: float) -> np.ndarray:
    """Per path point: min over cells within radius_mm of (top - inner), mm."""
    engine = _engine_of(rig)
    wp = engine.material
    assert isinstance(wp, Workpiece)
    p_s = (ctx.plan.surface_path.points.xyz - engine.t_sr) @ engine.r_sr
    x, y = wp.grid.axes()
    cell = wp.grid.cell_mm
    left = wp.top_z_mm - wp.truth.inner_z_mm
    out = np.full(len(p_s), np.nan)
    r = int(np.ceil(radius_mm / cell))
    for k, (px, py) in enumerate(p_s[:, :2]):
        ix = int(np.clip(np.searchsorted(x, px), 0, len(x) - 1))
        iy = int(np.clip(np.searchsorted(y, py), 0, len(y) - 1))
        sl = (slice(max(iy - r, 0), iy + r + 1), slice(max(ix - r, 0), ix + r + 1))
        xx, yy = np.meshgrid(x[sl[1]], y[sl[0]])
        near = (xx - px) ** 2 + (yy - py) ** 2 <= radius_mm**2
        if near.any():
            out[k] = float(left[sl][near].min())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("task")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--radius", type=float, default=0.1, help="mm around each path point")
    ap.add_argument("--tol-um", type=float, default=15.0, help="the damage tolerance to report")
    ap.add_argument("--out", required=True, help="JSON lines, one row per pass")
    a = ap.parse_args()

    rows: list[dict[str, Any]] = []
    original = sa.StateAdaptive._mill

    def traced(
        self: sa.StateAdaptive,
        ctx: ControlContext,
        rig: Rig,
        pts: np.ndarray,
        idx: np.ndarray,
        record: bool = True,
    ) -> Any:
        done = original(self, ctx, rig, pts, idx, record)
        wp = _engine_of(rig).material
        assert isinstance(wp, Workpiece)
        gamma = self._gamma_by_point(ctx) if ctx.gamma_by_index else None
        through = ctx.through_points
        rows.append(
            {
                "pass": len(rows),
                "state": ctx.state.name,
                "refinements": ctx.refinement_iterations,
                "depth_mm": ctx.depth_mm.tolist(),
                "target_mm": (
                    None if ctx.refinement_target_mm is None else ctx.refinement_target_mm.tolist()
                ),
                "left_mm": left_under_path(rig, ctx, a.radius).tolist(),
                "max_overcut_mm": float(wp._damage.max_overcut_mm),
                "damage_events": wp._damage.events,
                "gamma": None if gamma is None else gamma.tolist(),
                "through": None if through is None else through.astype(int).tolist(),
                "thrust_n": done.thrust_n.tolist(),
                "lag_mm": None if ctx.lag_mm is None else ctx.lag_mm.tolist(),
            }
        )
        return done

    sa.StateAdaptive._mill = traced  # type: ignore[method-assign]
    cfg = api.configure(a.task, "recorder.name=null", *a.sets, seed=a.seed)
    report = api.run(cfg)
    with open(a.out, "w") as f:
        if report.plan is not None:
            plan = report.plan
            head = {
                "d_p_mm": plan.thickness.depths_mm.tolist(),
                "regions": {k: list(v) for k, v in plan.regions.items()},
                "layer_depths_mm": (
                    None if plan.layer_depths_mm is None else plan.layer_depths_mm.tolist()
                ),
            }
            f.write(json.dumps({"plan": head}) + "\n")
        for r in rows:
            f.write(json.dumps(r) + "\n")
    ev = report.evaluation or {}
    print(
        f"outcome {report.outcome} / {ev.get('outcome')}, refinements "
        f"{report.refinement_iterations}, fault {report.fault}"
    )
    print(
        f"bridge cells {ev.get('bridge_cells')}, ligament breaks {ev.get('ligament_breaks')}, "
        f"damage events {ev.get('damage_events')} ({ev.get('probe_damage_events')} of them "
        f"probe readings), max overcut {1e3 * float(ev.get('max_overcut_mm', float('nan'))):.1f} um"
    )
    first_bad = None
    for r in rows:
        left = np.array(r["left_mm"]) * 1e3
        print(
            f"pass {r['pass']:3d} {r['state']:5s} ref {r['refinements']:3d} "
            f"depth {min(r['depth_mm']):.3f}-{max(r['depth_mm']):.3f} "
            f"left min {np.nanmin(left):7.1f} max {np.nanmax(left):7.1f} um, "
            f"through-pts {int(np.sum(left < 0))}, reach {r['max_overcut_mm'] * 1e3:6.1f}"
        )
        if first_bad is None and r["max_overcut_mm"] * 1e3 > a.tol_um:
            first_bad = r
    if first_bad is not None:
        left = np.array(first_bad["left_mm"]) * 1e3
        print(f"first pass past {a.tol_um} um: {first_bad['pass']} ({first_bad['state']})")
        for k in np.argsort(left)[:8]:
            print(
                f"  point {k:3d} left {left[k]:7.1f} um depth {first_bad['depth_mm'][k]:.4f} "
                f"gamma {None if first_bad['gamma'] is None else round(first_bad['gamma'][k], 3)} "
                f"through {None if first_bad['through'] is None else first_bad['through'][k]}"
            )


if __name__ == "__main__":
    main()
