"""The mutable workpiece: 2.5-D removal, cutting force and compliance, probing, outcome.

All in {Specimen} mm, N, s. Equations in docs/sim-world.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.errors import InputError
from biomill_hardware.material import kernel, ligament
from biomill_hardware.material.fields import smooth_field
from biomill_hardware.material.params import (
    FT_NOISE_N,
    FT_NOISE_NMM,
    SUPPORT_REACH_MM,
    MaterialParams,
    draw_material,
)
from biomill_hardware.specimens.truth import Grid, SpecimenTruth

GROOVE_FRACTION = 0.1
"""A cell belongs to a groove once a tenth of its original thickness is removed (what a
ligament of 90 % of the plate takes from the support is ~0, ``ligament.support_loss``)."""
BRIDGE_TOL_MM = 0.06
"""Bridges of remaining shell narrower than this are snapped when the flap is lifted
(modelling choice, three grid cells)."""

FLOOR_MM = 0.005
"""A ligament cracks along its floor: the cells of its ray's sector within this of its thinnest (a
ball burr's floor within 5 um of its bottom is ~0.14 mm wide, seven cells; modelling
choice)."""
FLOOR_REACH_MM = 0.5
"""A ray's floor lies within the burr's radius of its thinnest cell."""

FLAP_MARGIN_MM = 0.3
"""The flap's interior and the outer shell are judged this far from the nominal contour: past
the groove's half-width at breakthrough (~0.07-0.15 mm for a 0.5 mm burr) plus the burr's
lateral error (the arm's gear error, up to ~0.07 mm; docs/sim-robot.md)."""

Outcome = Literal["success", "membrane_damage", "incomplete"]


@dataclass(frozen=True)
class CutResult:
    """One swept segment: ``force_n`` (3,) on the burr in {Specimen}; removed shell cells and
    volume; whether this segment damaged the membrane and how far (mm) it went past the inner
    boundary at its deepest (negative: it stayed above)."""

    force_n: FloatArray
    removed_cells: int
    removed_mm3: float
    membrane_damage: bool
    overcut_mm: float


@dataclass(frozen=True)
class Evaluation:
    """The outcome of one trial, for evaluators."""

    outcome: Outcome
    membrane_damage: bool
    detachable: bool
    bridge_cells: int
    removed_mm3: float
    max_overcut_mm: float
    damage_events: int
    probe_damage_events: int
    """Of ``damage_events``, the probe readings that stretched the membrane too far."""
    ligament_breaks: int
    """Probe readings that broke ligament under a groove (the flap came loose there)."""
    sim_time_s: float
    wall_time_s: float


@dataclass
class _Damage:
    events: int = 0
    max_overcut_mm: float = -np.inf
    probe_events: int = 0


@dataclass
class Workpiece:
    """The specimen's current state. ``Workpiece(truth)``; ``truth.material`` must be a
    ``MaterialParams`` (as ``make_specimen`` draws it) unless ``material`` is given.
    """

    truth: SpecimenTruth
    material: MaterialParams | None = None
    top_z_mm: FloatArray = field(init=False)
    removed_mm3: float = field(init=False, default=0.0)
    _damage: _Damage = field(init=False, default_factory=_Damage)
    _broken: NDArray[np.bool_] = field(init=False)
    _breaks: int = field(init=False, default=0)
    _near: dict[tuple[int, int], _Near] = field(init=False, default_factory=dict)
    """Support and ligaments seen from a cell, until the next removal or break (a probe's
    readings all fall in one or two cells)."""
    _milled: tuple[slice, slice] | None = field(init=False, default=None)
    """The box of every cell milled below its outer surface, until the next removal (None:
    not known; an empty box where nothing is milled)."""
    _grooves: tuple[IntArray, IntArray, FloatArray, FloatArray] | None = field(
        init=False, default=None
    )
    """Every groove cell with bone above the through tolerance, broken or not (row-major):
    (iy, ix, ligament, plate), until the next removal (``_groove_cells``)."""
    _pressure: FloatArray = field(init=False)
    _x: FloatArray = field(init=False)
    _y: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        if self.material is None:
            if not isinstance(self.truth.material, MaterialParams):
                raise InputError("Workpiece: truth.material is not MaterialParams")
            self.material = self.truth.material
        self.top_z_mm = np.array(self.truth.outer_z_mm, dtype=np.float64)
        self._broken = np.zeros(self.truth.grid.shape, dtype=bool)
        g = self.truth.grid
        self._x, self._y = g.axes()
        m = self.material
        f = smooth_field(
            np.random.default_rng(m.field_seed), g.shape, g.cell_mm, m.pressure_corr_mm
        )
        s2 = np.log1p(m.pressure_cv**2)
        self._pressure = np.exp(np.sqrt(s2) * f - 0.5 * s2)  # lognormal, mean 1

    # ------------------------------------------------------------ helpers

    @property
    def params(self) -> MaterialParams:
        assert self.material is not None
        return self.material

    @property
    def grid(self) -> Grid:
        return self.truth.grid

    def _removed(self) -> None:
        """Forget what the last removal changed: the support seen from cells, the milled box."""
        self._near.clear()
        self._milled = None
        self._grooves = None

    def _milled_box(self) -> tuple[slice, slice]:
        """The box of the cells milled below their outer surface (empty if none)."""
        if self._milled is None:
            milled = self.top_z_mm < self.truth.outer_z_mm
            rows, cols = np.flatnonzero(milled.any(axis=1)), np.flatnonzero(milled.any(axis=0))
            if rows.size == 0:
                self._milled = (slice(0, 0), slice(0, 0))
            else:
                self._milled = (
                    slice(int(rows[0]), int(rows[-1]) + 1),
                    slice(int(cols[0]), int(cols[-1]) + 1),
                )
        return self._milled

    def _bbox(
        self, lo_xy: FloatArray | tuple[float, float], hi_xy: FloatArray | tuple[float, float]
    ) -> tuple[slice, slice] | None:
        """The cells whose centres lie in [lo, hi] (a sphere or capsule covers no other)."""
        g = self.grid
        j0, j1, i0, i1 = kernel.box_of(
            g.x0_mm,
            g.y0_mm,
            g.cell_mm,
            g.nx,
            g.ny,
            float(lo_xy[0]),
            float(lo_xy[1]),
            float(hi_xy[0]),
            float(hi_xy[1]),
        )
        if i0 >= i1 or j0 >= j1:
            return None
        return slice(j0, j1), slice(i0, i1)

    def _cell(self, xy: FloatArray) -> tuple[int, int]:
        g = self.grid
        iy, ix = kernel.cell_of(g.x0_mm, g.y0_mm, g.cell_mm, g.nx, g.ny, float(xy[0]), float(xy[1]))
        return int(iy), int(ix)

    def _normal(self, iy: int, ix: int) -> FloatArray:
        out: FloatArray = np.array(
            kernel.normal_at(self.truth.outer_z_mm, self.grid.cell_mm, iy, ix)
        )
        return out

    def local_k_b(self, xy: FloatArray) -> float:
        """Intact stiffness at ``xy``: the specimen's k_b scaled by (t / t_site)^2 (Reissner)."""
        iy, ix = self._cell(xy)
        m = self.params
        return float(
            kernel.local_stiffness(
                self.truth.outer_z_mm,
                self.truth.inner_z_mm,
                iy,
                ix,
                m.k_b_n_per_mm,
                m.site_thickness_mm,
            )
        )

    def through_mask(self) -> NDArray[np.bool_]:
        """Cells milled through to within ``through_tol_mm`` of the inner boundary, or whose
        ligament a probe broke."""
        tol = self.params.through_tol_mm
        mask: NDArray[np.bool_] = (self.top_z_mm <= self.truth.inner_z_mm + tol) | self._broken
        return mask

    def _rays(self, xy: FloatArray) -> _Rays:
        """72 rays from ``xy`` out to ``SUPPORT_REACH_MM``: per ray and step whether the cell
        is a groove (>= GROOVE_FRACTION of its thickness milled) and whether it is milled
        through (or broken); per ray its ligament (the thinnest groove
        cell above the through tolerance; 0 at its first through cell, inf with no groove),
        the plate's thickness there above the tolerance, and where it meets the groove."""
        m = self.params
        g = self.grid
        ang = np.linspace(0.0, 2 * np.pi, 72, endpoint=False)
        s = np.arange(g.cell_mm, SUPPORT_REACH_MM, g.cell_mm)
        px = xy[0] + np.cos(ang)[:, None] * s[None, :]
        py = xy[1] + np.sin(ang)[:, None] * s[None, :]
        ix = np.round((px - g.x0_mm) / g.cell_mm).astype(np.int64)
        iy = np.round((py - g.y0_mm) / g.cell_mm).astype(np.int64)
        ok = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
        ix, iy = np.clip(ix, 0, g.nx - 1), np.clip(iy, 0, g.ny - 1)
        top = self.top_z_mm[iy, ix]
        outer = self.truth.outer_z_mm[iy, ix]
        inner = self.truth.inner_z_mm[iy, ix]
        # Only milled cells: where the scan shows no bone (a mouse vault's steep flanks,
        # which vertical rays miss) the plate goes on out of the height field's view, and
        # an unmilled cell is no free edge.
        milled = ok & (top < outer)
        groove = milled & (outer - top >= GROOVE_FRACTION * (outer - inner))
        gap = milled & (top <= inner + m.through_tol_mm)
        through = gap | (milled & self._broken[iy, ix])
        left = np.where(through, 0.0, np.clip(top - inner - m.through_tol_mm, 0.0, None))
        j = np.argmin(np.where(groove, left, np.inf), axis=1)
        k = np.arange(len(j))
        lig = np.where(groove[k, j], left[k, j], np.inf)
        lig_at = s[j]
        full = np.clip(outer - inner - m.through_tol_mm, 1e-6, None)[k, j]
        # where the ray meets the groove: its first through cell, else the groove's edge
        at = np.where(
            through.any(axis=1), s[np.argmax(through, axis=1)], s[np.argmax(groove, axis=1)]
        )
        return _Rays(groove, through, lig, full, at, gap, lig_at)

    def support_loss(self, xy: FloatArray) -> float:
        """Lambda in [0, 1]: of the directions (72 rays out to the support radius) in which a
        milled groove lies near ``xy``, the support lost along the groove: each ray's ligament
        (its thinnest groove cell) keeps s = 1 - lambda(t) of its support
        (``ligament.support_loss``; 0 where through), weighted by the length of ligament
        the ray stands for over its distance^p, and raised to 1 + g F where a share F of that
        weight is through (``ligament``; fitted to the plate FEM, ``ligament_fem``). 0 with no
        groove near."""
        return self._seen_from(xy).support_loss

    def membrane_span_mm(self, xy: FloatArray) -> float:
        """Width of the narrowest milled-through groove near ``xy`` (a crack is no gap), the
        span of membrane between the flap's edge and the rim: the shortest chord of the 72
        rays across their first through-run (from inside a flap every ray crosses the whole
        groove, so the shortest chord is the one across it). Runs cut off at the rays' reach
        count only if no ray crosses a run whole. inf where nothing near is through."""
        return self._seen_from(xy).span_cells * self.grid.cell_mm

    # ------------------------------------------------------------ probing

    def probe_force_magnitude(
        self, xy: FloatArray, indentation_mm: float, support: tuple[float, float] | None = None
    ) -> float:
        """F(delta) N of a non-spinning burr pressed ``indentation_mm`` past contact at ``xy``:
        k_b delta up to delta_c, then k_t beyond, k_t = k_b (1 - Lambda (1 - k_t/k_b)).
        ``support``: (k_b, Lambda) at ``xy`` if already known (they change over cells, not
        over the micrometres a balance iteration moves)."""
        if indentation_mm <= 0.0:
            return 0.0
        m = self.params
        k_b, lam = support if support is not None else (self.local_k_b(xy), self.support_loss(xy))
        k_t = k_b * (1.0 - lam * (1.0 - m.kt_ratio))
        dc = m.soften_after_mm
        if indentation_mm <= dc:
            return k_b * indentation_mm
        return k_b * dc + k_t * (indentation_mm - dc)

    def indentation(self, p_mm: FloatArray, radius_mm: float) -> float:
        """How far the sphere at ``p_mm`` reaches below the current top surface (mm)."""
        p = np.asarray(p_mm, dtype=np.float64)
        box = self._bbox(p[:2] - radius_mm, p[:2] + radius_mm)
        if box is None:
            return 0.0
        sy, sx = box
        return float(
            kernel.max_indentation(self._x[sx], self._y[sy], self.top_z_mm[sy, sx], p, radius_mm)
        )

    def probe(
        self, p_mm: ArrayLike, radius_mm: float, compliance_mm_n: ArrayLike | None = None
    ) -> FloatArray:
        """Force (3,) N on a non-spinning burr centred at ``p_mm``, along the surface normal.

        With ``compliance_mm_n`` (3, 3) (the tool side's compliance, mm/N, {Specimen}),
        ``p_mm`` is where the burr would be without load and the force is the quasi-static
        balance F = f(p + c_n F n), c_n = n^T C n. A shell of ~500 N/mm against a servoed arm
        of ~10-100 N/mm is too stiff to couple explicitly at a control rate: a force held for
        a period overshoots and the burr chatters off the surface.

        Pushing unsupported structure (Lambda >= 0.5) further than the membrane across the
        groove beside it can stretch (``MEMBRANE_FAILURE_STRAIN``) counts as membrane damage."""
        p = np.asarray(p_mm, dtype=np.float64).reshape(3)
        unloaded = self.indentation(p, radius_mm)
        if unloaded == 0.0:
            # Clear of the surface unloaded: the balance's first step, f(0), would hold zero
            # force. Most periods of an approach end here.
            return np.zeros(3)
        iy, ix = self._cell(p[:2])
        n = self._normal(iy, ix)
        if compliance_mm_n is not None:
            c_n = float(n @ np.asarray(compliance_mm_n, dtype=np.float64) @ n)
            mag, _ = self._balance(p, n, c_n, radius_mm, unloaded)
            p = p + c_n * mag * n
        delta = self.indentation(p, radius_mm) * n[2]  # along the normal, not the vertical
        if delta <= 0.0:
            return np.zeros(3)
        at = _contact_xy(p, n, radius_mm)
        mag = self.probe_force_magnitude(at, delta)
        if self._fracture(at, mag):  # the flap gives: the same push meets less support
            if compliance_mm_n is not None:
                p0 = np.asarray(p_mm, dtype=np.float64).reshape(3)
                return self.probe(p0, radius_mm, compliance_mm_n)
            mag = self.probe_force_magnitude(at, delta)
        if self._tears(at, delta):
            self._damage.events += 1
            self._damage.probe_events += 1
        out: FloatArray = mag * n
        return out

    def _tears(self, xy: FloatArray, delta_mm: float) -> bool:
        """Whether pushing the structure at ``xy`` in by ``delta_mm`` tears the membrane."""
        eps = self.params.membrane_failure_strain
        reach = np.sqrt((1.0 + eps) ** 2 - 1.0)  # delta / span at the failure strain
        if delta_mm <= reach * self.grid.cell_mm:  # no span is narrower than a cell
            return False
        near = self._seen_from(xy)
        return near.support_loss >= 0.5 and delta_mm > reach * near.span_cells * self.grid.cell_mm

    def _seen_from(self, xy: FloatArray) -> _Near:
        """What the structure looks like from the cell of ``xy`` (cast from its centre)."""
        key = self._cell(xy)
        near = self._near.get(key)
        if near is None:
            centre = np.array([self._x[key[1]], self._y[key[0]]])
            rays = self._rays(centre)
            cells, unit = self._stressed(centre, rays)
            near = _Near(_support_loss(rays), _span_cells(rays.gap), cells, unit)
            self._near[key] = near
        return near

    def _stressed(
        self, xy: FloatArray, rays: _Rays, bridges: bool = True
    ) -> tuple[tuple[IntArray, IntArray], FloatArray]:
        """The ligament cells a probe at ``xy`` stresses, (iy, ix), and their peak bending
        stress per newton (MPa/N). A ligament is the floor of a ray that still holds the flap:
        the cells of the ray's sector within ``FLOOR_MM`` of its thinnest (the walls
        of a groove milled through hold nothing). Its stress: ``ligament.stress_mpa`` within
        the support radius and, where part of the groove is through, at least
        ``ligament.bridge_stress_mpa`` wherever it lies (a flap held on a few bridges loads
        them with what the whole ring shared; ``bridges`` False: the local stress alone)."""
        m = self.params
        w, share = _ray_weights(rays)
        holding = (w > 0) & ~rays.through.any(axis=1) & np.isfinite(rays.lig)
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64)), np.zeros(0)
        if not holding.any():
            return empty
        bridged = bridges and share > 0.0
        reach = m.support_radius_mm
        if bridged:
            reach = max(reach, float(rays.lig_at[holding].max()) + FLOOR_REACH_MM)
        found = self._ligaments(xy, reach)
        if found is None:
            return empty
        (iy, ix), dist, left, full = found
        n_rays = len(rays.lig)
        dx = self._x[ix] - xy[0]
        dy = self._y[iy] - xy[1]
        # the ray whose sector each cell lies in (72 sectors centred on the rays)
        ray = np.round(np.arctan2(dy, dx) % (2 * np.pi) / (2 * np.pi / n_rays)).astype(np.int64)
        ray %= n_rays
        # A ray through the groove's end may still have ligament in its sector beside it: a
        # through ray next to a holding one takes that one's ligament (the bridge's ends).
        ref = np.where(holding, np.arange(n_rays), -1)
        for step in (-1, 1):
            ref = np.where(
                (ref < 0) & np.roll(holding, step), np.roll(np.arange(n_rays), step), ref
            )
        ray = ref[ray]
        held = ray >= 0
        ray = np.where(held, ray, 0)
        floor = (
            held
            & (np.abs(dist - rays.lig_at[ray]) <= FLOOR_REACH_MM)
            & (left <= rays.lig[ray] + FLOOR_MM)
        )
        unit = np.zeros(dist.shape)
        near = floor & (dist <= m.support_radius_mm)
        unit[near] = ligament.stress_mpa(1.0, dist[near], left[near], full[near])
        if bridged:
            sigma = ligament.bridge_stress_mpa(1.0, share, rays.lig_at, rays.lig, rays.full)
            unit = np.where(floor, np.maximum(unit, sigma[ray]), unit)
        keep = floor & (unit > 0.0)
        return (iy[keep], ix[keep]), unit[keep]

    def _groove_cells(self) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
        """Every groove cell with bone left above the through tolerance, in row-major order:
        (iy, ix), that bone and the plate's thickness above the tolerance (mm). Kept until
        the next removal: probing removes nothing, and each lookup after a ligament broke
        rescanned the whole milled box (~1 ms of a ~5 ms lookup in the egg demo)."""
        if self._grooves is None:
            m = self.params
            # a ligament is a groove cell, so milled: only the milled box can hold one
            sy, sx = self._milled_box()
            top = self.top_z_mm[sy, sx]
            outer = self.truth.outer_z_mm[sy, sx]
            inner = self.truth.inner_z_mm[sy, sx]
            left = top - inner - m.through_tol_mm
            groove = (top < outer) & (outer - top >= GROOVE_FRACTION * (outer - inner))
            jy, jx = np.nonzero(groove & (left > 0.0))
            full = np.clip(outer[jy, jx] - inner[jy, jx] - m.through_tol_mm, 1e-3, None)
            self._grooves = (jy + sy.start, jx + sx.start, left[jy, jx], full)
        return self._grooves

    def _ligaments(
        self, xy: FloatArray, reach_mm: float
    ) -> tuple[tuple[IntArray, IntArray], FloatArray, FloatArray, FloatArray] | None:
        """The intact ligament cells within ``reach_mm`` of ``xy`` (row-major order): their
        (iy, ix), distance from ``xy``, ligament and plate above the through tolerance (mm).
        None if there are none. Only the candidates' distances are computed: over the whole
        box, its hypot (and ``_stressed``'s arctan2) were half of a support lookup."""
        box = self._bbox(xy - reach_mm, xy + reach_mm)
        if box is None:
            return None
        sy, sx = box
        gy, gx, left, full = self._groove_cells()
        # row-major, so the box's rows are one run of the list
        a, b = np.searchsorted(gy, (sy.start, sy.stop))
        gy, gx, left, full = gy[a:b], gx[a:b], left[a:b], full[a:b]
        pick = (gx >= sx.start) & (gx < sx.stop)
        pick[pick] = ~self._broken[gy[pick], gx[pick]]
        iy, ix = gy[pick], gx[pick]
        dist = np.hypot(self._x[ix] - xy[0], self._y[iy] - xy[1])
        inside = dist <= reach_mm
        if not inside.any():
            return None
        return (iy[inside], ix[inside]), dist[inside], left[pick][inside], full[pick][inside]

    def breaking_load_n(self, xy: FloatArray) -> float:
        """The probe force at ``xy`` that breaks the weakest ligament near it (inf: none)."""
        unit = self._seen_from(xy).unit_stress
        return float(self.params.strength_mpa / unit.max()) if unit.size else float("inf")

    def _fracture(self, xy: FloatArray, force_n: float) -> bool:
        """Break the ligament the probe's force at ``xy`` overstresses (``ligament``): the
        groove cells within the support radius whose ligament's stress passes the strength.
        Whether any broke."""
        near = self._seen_from(xy)
        breaks = force_n * near.unit_stress > self.params.strength_mpa
        if not breaks.any():
            return False
        self._broken[near.cells[0][breaks], near.cells[1][breaks]] = True
        self._breaks += 1
        self._near.clear()
        return True

    def _balance(
        self,
        p_free: FloatArray,
        n: FloatArray,
        c_n: float,
        radius_mm: float,
        indentation_mm: float | None = None,
    ) -> tuple[float, int]:
        """Solve F = f(p_free + c_n F n) by bisection (F - f is monotone in F).
        ``indentation_mm``: the unloaded burr's, where the caller has it (f(0) needs it)."""
        # (a ligament that breaks on the way is the caller's, ``probe``: it re-balances)
        if indentation_mm is None:
            indentation_mm = self.indentation(p_free, radius_mm)
        delta = indentation_mm * n[2]
        if delta <= 0.0:
            return 0.0, 0
        # Looked up only in contact: in the air of an approach, every cell crossed cost its
        # rays and ligaments (~2 ms) for nothing, a third of the demo's probing CPU.
        at = _contact_xy(p_free, n, radius_mm)
        support = (self.local_k_b(at), self.support_loss(at))
        hi = self.probe_force_magnitude(p_free[:2], delta, support)
        if hi <= 0.0 or c_n <= 0.0:
            return hi, 0
        # The bisection on [0, hi] in one compiled call (kernel.py: ~20 steps of f there
        # instead of ~20 Python calls of ~15 us, once per control period in contact).
        g, m = self.grid, self.params
        lo, k = kernel.probe_balance(
            self._x,
            self._y,
            self.top_z_mm,
            g.x0_mm,
            g.y0_mm,
            g.cell_mm,
            p_free,
            n,
            c_n,
            radius_mm,
            support[0],
            support[1],
            m.kt_ratio,
            m.soften_after_mm,
            hi,
        )
        return float(lo), int(k)

    # ------------------------------------------------------------ milling

    def carve(self, mask: NDArray[np.bool_], z_mm: FloatArray | float) -> None:
        """Lower the top to ``z_mm`` where ``mask`` (a state set up by hand, as a test or a
        calibration protocol does; ``mill`` is the burr's way)."""
        z = np.broadcast_to(np.asarray(z_mm, dtype=np.float64), self.top_z_mm.shape)
        self.top_z_mm[mask] = np.minimum(self.top_z_mm[mask], z[mask])
        self._removed()

    def mill(
        self, p0_mm: ArrayLike, p1_mm: ArrayLike, radius_mm: float, spinning: bool
    ) -> CutResult:
        """Sweep the burr centre from ``p0_mm`` to ``p1_mm`` (mm, {Specimen}).

        Spinning: tool and structure deflect by the lift at which the thrust of the engaged
        depth balances it (quasi-static), so the cut is that much shallower; runout enlarges
        the cutting sphere; material above the capsule's lower envelope is removed
        (top = min(top, env)).
        Not spinning: nothing is removed and the force is the probing response at ``p1_mm``.
        """
        p0 = np.asarray(p0_mm, dtype=np.float64).reshape(3)
        p1 = np.asarray(p1_mm, dtype=np.float64).reshape(3)
        if not spinning:
            return CutResult(self.probe(p1, radius_mm), 0, 0.0, False, -np.inf)
        m = self.params
        force = np.zeros(3)
        # the whole sweep in one compiled call (kernel.py): box, local stiffness, thrust
        # balance, envelope and the in-place height update of top_z_mm
        removed_cells, height, overcut = kernel.mill_segment(
            self._x,
            self._y,
            self.top_z_mm,
            self.truth.inner_z_mm,
            self.truth.outer_z_mm,
            self._pressure,
            p0,
            p1,
            radius_mm + m.runout_mm,
            m.k_b_n_per_mm,
            m.site_thickness_mm,
            1.0 / m.tool_stiffness_n_per_mm,
            m.line_load_n_per_mm,
            m.tangential_ratio,
            force,
        )
        vol = height * self.grid.cell_mm**2
        self.removed_mm3 += vol
        if removed_cells:
            self._removed()
        damage = overcut > m.damage_tol_mm
        if damage:
            self._damage.events += 1
        self._damage.max_overcut_mm = max(self._damage.max_overcut_mm, overcut)
        return CutResult(force, removed_cells, vol, bool(damage), overcut)

    # ------------------------------------------------------------ outcome

    def membrane_damaged(self) -> bool:
        return self._damage.events > 0

    @property
    def probe_damage_events(self) -> int:
        """Probe readings so far that stretched the membrane past its failure strain (one per
        control period while it lasts)."""
        return self._damage.probe_events

    def detachable(self, contour_xy: ArrayLike) -> tuple[bool, int]:
        """Whether the flap inside the closed polygon ``contour_xy`` (N, 2) is free: after
        removing bridges narrower than ``BRIDGE_TOL_MM``, no connected piece of not-milled-
        through shell joins the flap's interior (cells inside the contour, farther than
        ``FLAP_MARGIN_MM`` from it, or its innermost half for a smaller window) to the shell
        outside (cells outside it, farther than ``FLAP_MARGIN_MM``). The band between is where
        the groove runs: it may wander off the nominal contour (the arm's gear error moves the
        burr by tens of micrometres), and a flap reaching across the contour line there is
        still free. Also returns the number of bridge cells (not-through cells of joining
        pieces within one burr diameter of the contour)."""
        poly = np.asarray(contour_xy, dtype=np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
            raise InputError("detachable: contour_xy must be (N >= 3, 2)")
        inside = _inside_polygon(self._x, self._y, poly)
        cell = self.grid.cell_mm
        d_in = ndimage.distance_transform_edt(inside) * cell
        d_out = ndimage.distance_transform_edt(~inside) * cell
        core = d_in > min(FLAP_MARGIN_MM, 0.5 * float(d_in.max()))
        far = d_out > FLAP_MARGIN_MM
        solid = ~self.through_mask()
        half = max(1, round(0.5 * BRIDGE_TOL_MM / cell))
        yy, xx = np.mgrid[-half : half + 1, -half : half + 1]
        disk = xx**2 + yy**2 <= half**2
        solid_open = ndimage.binary_opening(solid, structure=disk)
        lab, n = ndimage.label(solid_open)
        if n == 0:
            return True, 0
        ids_in = np.unique(lab[core & solid_open])
        ids_out = np.unique(lab[far & solid_open])
        both = np.intersect1d(ids_in[ids_in > 0], ids_out[ids_out > 0])
        if both.size == 0:
            return True, 0
        bridge = np.isin(lab, both) & solid
        # count the connecting cells near the contour: within one burr diameter of it
        return False, int(np.count_nonzero(bridge & _near_polygon(self._x, self._y, poly, 1.0)))

    def evaluate(
        self, contour_xy: ArrayLike, *, sim_time_s: float = 0.0, wall_time_s: float = 0.0
    ) -> Evaluation:
        """Outcome at termination: membrane damage if any segment or probe damaged it, else
        incomplete if the flap is not detachable, else success."""
        free, bridges = self.detachable(contour_xy)
        damaged = self.membrane_damaged()
        outcome: Outcome = "membrane_damage" if damaged else ("success" if free else "incomplete")
        return Evaluation(
            outcome=outcome,
            membrane_damage=damaged,
            detachable=free,
            bridge_cells=bridges,
            removed_mm3=self.removed_mm3,
            max_overcut_mm=float(self._damage.max_overcut_mm),
            damage_events=self._damage.events,
            probe_damage_events=self._damage.probe_events,
            ligament_breaks=self._breaks,
            sim_time_s=sim_time_s,
            wall_time_s=wall_time_s,
        )


def _contact_xy(centre: FloatArray, n: FloatArray, radius_mm: float) -> FloatArray:
    """Where a ball at ``centre`` touches a surface of normal ``n``: the structure's support
    there, not under the ball's centre, bears the probe (on a 30 deg slope the two lie
    r sin 30 = 0.25 mm apart for the 0.5 mm burr)."""
    out: FloatArray = centre[:2] - radius_mm * n[:2]
    return out


def _inside_polygon(x: FloatArray, y: FloatArray, poly: FloatArray) -> NDArray[np.bool_]:
    """Even-odd test of every cell centre against the closed polygon ``poly`` (N, 2)."""
    xx = x[None, :]
    yy = y[:, None]
    inside = np.zeros((len(y), len(x)), dtype=bool)
    n = len(poly)
    for k in range(n):
        xa, ya = poly[k]
        xb, yb = poly[(k + 1) % n]
        if ya == yb:
            continue
        cross = (ya > yy) != (yb > yy)
        xi = xa + (yy - ya) * (xb - xa) / (yb - ya)
        inside ^= cross & (xx < xi)
    return inside


def _near_polygon(
    x: FloatArray, y: FloatArray, poly: FloatArray, dist_mm: float
) -> NDArray[np.bool_]:
    near = np.zeros((len(y), len(x)), dtype=bool)
    xx = x[None, :]
    yy = y[:, None]
    n = len(poly)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        d = b - a
        ll = float(d @ d)
        t = np.clip(((xx - a[0]) * d[0] + (yy - a[1]) * d[1]) / max(ll, 1e-12), 0.0, 1.0)
        near |= (xx - a[0] - t * d[0]) ** 2 + (yy - a[1] - t * d[1]) ** 2 <= dist_mm**2
    return near


def ft_noise(rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """One sample of F/T sensor noise: force (3,) N and torque (3,) N mm."""
    return rng.normal(0.0, FT_NOISE_N, 3), rng.normal(0.0, FT_NOISE_NMM, 3)


def removal_throughput(seconds: float = 1.0) -> float:
    """Cells/s of the removal kernel: a 0.5 mm burr sweeping 1 um steps (1 kHz at 1 mm/s)
    along a circle of 3 mm radius 0.1 mm deep in a flat 0.32 mm shell on a 20 um grid.
    Counts every cell of each segment's bounding box the kernel evaluates, over the time
    spent in ``Workpiece.mill`` only (process CPU time: on a shared machine the wall clock
    also counts waiting for a core)."""
    from biomill_hardware.specimens.common import flat_plate

    truth = flat_plate("egg", 4.0, 0.32, None)
    wp = Workpiece(truth, draw_material("egg", np.random.default_rng(0), 0.32, 21.5))
    step = 0.001
    r_d = 0.5
    cells = 0
    k = 0
    z = 0.5 - 0.1
    r_cut = r_d + wp.params.runout_mm
    spent = 0.0
    while True:
        a0, a1 = k * step / 3.0, (k + 1) * step / 3.0
        p0 = np.array([3 * np.cos(a0), 3 * np.sin(a0), z])
        p1 = np.array([3 * np.cos(a1), 3 * np.sin(a1), z])
        t0 = time.process_time()
        wp.mill(p0, p1, r_d, True)
        spent += time.process_time() - t0
        box = wp._bbox(np.minimum(p0[:2], p1[:2]) - r_cut, np.maximum(p0[:2], p1[:2]) + r_cut)
        if box is not None:
            cells += (box[0].stop - box[0].start) * (box[1].stop - box[1].start)
        k += 1
        if k % 100 == 0 and spent >= seconds:
            break
    return cells / spent


class _Near(NamedTuple):
    support_loss: float
    span_cells: float
    cells: tuple[IntArray, IntArray]
    """The intact ligament cells within the support radius, (iy, ix)."""
    unit_stress: FloatArray
    """Their peak stress per newton at the probe (MPa/N)."""


class _Rays(NamedTuple):
    groove: NDArray[np.bool_]
    through: NDArray[np.bool_]
    lig: FloatArray
    full: FloatArray
    at: FloatArray
    gap: NDArray[np.bool_]
    """Milled through (a crack opens no gap for the membrane to stretch across)."""
    lig_at: FloatArray
    """Where along each ray its ligament lies (mm from the ray's origin)."""


def _ray_weights(rays: _Rays) -> tuple[FloatArray, float]:
    """Each ray's weight (the length of ligament it stands for over its distance^p; 0 with
    no groove) and the share of that weight milled through (or broken), F."""
    at = rays.at
    has_groove = rays.groove.any(axis=1)
    if not has_groove.any():
        return np.zeros(len(at)), 0.0
    thr = rays.through.any(axis=1)
    # where each ray meets its ligament, and the length of ligament the ray stands for
    ang = np.linspace(0.0, 2 * np.pi, len(at), endpoint=False)
    px, py = at * np.cos(ang), at * np.sin(ang)
    ell = 0.5 * (
        np.hypot(np.roll(px, -1) - px, np.roll(py, -1) - py)
        + np.hypot(np.roll(px, 1) - px, np.roll(py, 1) - py)
    )
    ell = np.minimum(ell, 5.0 * at * (ang[1] - ang[0]))  # not across a jump to another groove
    w: FloatArray = np.where(has_groove, ell * at ** (-ligament.DISTANCE_POWER), 0.0)
    return w, float(np.sum(w * thr) / np.sum(w))


def _support_loss(rays: _Rays) -> float:
    """Lambda from ``Workpiece._rays`` (see ``Workpiece.support_loss``)."""
    w, through_share = _ray_weights(rays)
    if not w.any():
        return 0.0
    thr = rays.through.any(axis=1)
    kept = (1.0 - ligament.support_loss(rays.lig, rays.full)) ** (
        1.0 + ligament.MOMENT_GAIN * through_share
    )
    return float(1.0 - np.sum(w * np.where(thr, 0.0, kept)) / np.sum(w))


def _span_cells(through: NDArray[np.bool_]) -> float:
    """The shortest first through-run over the rays, in cells (see
    ``Workpiece.membrane_span_mm``); inf where no ray meets one."""
    whole: list[int] = []
    cut: list[int] = []
    for row in through[through.any(axis=1)]:
        rest = row[int(np.argmax(row)) :]
        if rest.all():
            cut.append(len(rest))
        else:
            whole.append(int(np.argmin(rest)))
    runs = whole or cut
    return float(min(runs)) if runs else float("inf")
