"""Prior-to-target registrars: T_{Pri->Mi} from the prior's S (with L) to a labelled target.

``semantic_icp`` is the paper's method (Sec. IV-C): a RANSAC initialisation over
class-consistent correspondences, then ICP whose correspondences are searched only within
identical anatomical classes (one KD-tree per class), minimising eq. TpritoMi,
sum ||q_i - T p_i||^2 over the matched pairs (point-to-point; point-to-plane is a config
choice). ``geometric_icp`` is the baseline: FPFH-RANSAC plus point-to-plane ICP on geometry
alone, as Open3D provides them (the best of several RANSAC runs; see ``GeometricIcp``).

Both register the *target onto the prior* and return the inverse. The target is the patch a
microscope sees, the prior the whole dorsal vault; matching each observed point to the prior
is well posed, whereas most prior points have no partner in a patch. For fixed pairs the two
directions have the same cost (a rigid motion preserves distances), so eq. TpritoMi is
minimised either way, and fitness becomes the fraction of the *observed* points explained.

Both pick points on a voxel grid (the first point of each voxel, not Open3D's averaging) so
that labels, normals and indices survive, and ``correspondences`` index the caller's arrays:
column 0 the prior's vertices, column 1 the target's points.

Anchored fit (the default). The prior is a population average: an individual skull differs
from it in length (Bregma-Lambda 3.25-4.58 mm over the 16 shared scans against the prior's
4.23 mm), so no rigid motion matches the coronal and the lambdoid sutures at once, and a
whole-view fit either splits the difference or, on the shortest skulls, aligns the lambdoid
suture and misses Bregma by 0.7-0.9 mm (measured on the rendered scans with oracle labels).
Stereotaxy works the other way round: the frame is Bregma plus the direction to Lambda. So
with ``anchors`` (default Bregma and Lambda of the maga2017 scheme) the class-restricted ICP
is run once per anchor, each pair weighted by a Gaussian of its prior point's distance to
that anchor (``anchor_sigma_mm``), from several starts (shifts along the anchors' AP and ML
directions; the lowest anchor-weighted robust cost wins). The result puts the prior's first
anchor where the first fit puts it and turns the prior's anchor-to-anchor vector onto the
line between the two fitted anchors (the least rotation of the first fit that does so).
``anchors=()`` gives the whole-view fit of eq. TpritoMi as written.

Background (label 0) is, by default, excluded from ``semantic_icp``'s initialisation and ICP:
it is whatever lies outside the labelled regions (nasal, temporal and occipital bone at the
edge of the view), its extent depends on how the view is cropped, and it has no anatomical
counterpart to pin. ``include_background=True`` makes it a class of its own; on the 16 CT
scans (oracle labels) that raised the mean Bregma error of the whole-view fit from 0.16 to
0.24 mm (measured before the anchored fit became the default).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray, IntArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import InputError, RegistrationFailed
from biomill_core.frames import Mi, Pri
from biomill_core.geometry import Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Registrar
from biomill_core.values import Anatomy, LabelledPointCloud, RegistrationResult

_reg: Any = o3d.pipelines.registration  # Open3D is untyped


# ---------------------------------------------------------------- shared steps


def voxel_pick(xyz: FloatArray, voxel_mm: float) -> IntArray:
    """Indices (sorted) of the first point in each occupied cell of a ``voxel_mm`` grid."""
    keys = np.floor(xyz / voxel_mm).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    out: IntArray = np.sort(first).astype(np.int64)
    return out


def _cloud(xyz: FloatArray, normals: FloatArray) -> Any:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    return pcd


def _fpfh(xyz: FloatArray, normals: FloatArray, radius_mm: float) -> FloatArray:
    """(N, 33) FPFH descriptors; the given (oriented) normals are used, not re-estimated."""
    feat = _reg.compute_fpfh_feature(
        _cloud(xyz, normals), o3d.geometry.KDTreeSearchParamHybrid(radius=radius_mm, max_nn=100)
    )
    out: FloatArray = np.asarray(feat.data, dtype=np.float64).T
    return out


def _checkers(distance_mm: float) -> list[Any]:
    return [
        _reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
        _reg.CorrespondenceCheckerBasedOnDistance(distance_mm),
    ]


def _result(
    mi_to_pri: FloatArray,
    fitness: float,
    rmse: float,
    pairs_prior: IntArray,
    pairs_target: IntArray,
    t0: float,
) -> RegistrationResult:
    pri_to_mi = Transform(Mi, Pri, mi_to_pri).inverse()
    return RegistrationResult(
        transform=pri_to_mi,
        fitness=fitness,
        inlier_rmse_mm=rmse,
        correspondences=np.column_stack([pairs_prior, pairs_target]).astype(np.int64),
        seconds=time.perf_counter() - t0,
    )


def _check_fitness(name: str, fitness: float, rmse: float, min_fitness: float) -> None:
    if fitness < min_fitness:
        raise RegistrationFailed(
            f"{name}: fitness {fitness:.3f} is below min_fitness {min_fitness:.3f} "
            f"(inlier RMSE {rmse:.3f} mm); the target may not show the prior's anatomy"
        )


def _as_matrix(m: Any) -> FloatArray:
    out: FloatArray = np.array(m, dtype=np.float64)
    # Open3D returns float64 but not exactly orthonormal; re-orthonormalise for Transform.
    u, _, vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return out


# ---------------------------------------------------------------- geometric baseline


@dataclass(frozen=True)
class GeometricIcpConfig:
    """FPFH-RANSAC then point-to-plane ICP, the best of several hypotheses (mm throughout).

    ``feature_voxel_mm``: grid for FPFH and RANSAC; ``fpfh_radius_mm`` its neighbourhood;
    ``ransac_distance_mm``: inlier distance of RANSAC; ``hypotheses``: independent RANSAC
    runs (seeds ``seed``, ``seed + 1``, ...), each refined by ICP; ``ransac_iterations`` and
    ``ransac_confidence`` bound each run. ``voxel_mm``: grid for ICP;
    ``max_correspondence_mm``: ICP pair distance, also the inlier distance of the reported
    fitness (fraction of target points with a prior point that close) and RMSE; of the
    refined hypotheses with fitness at least ``min_fitness`` the one with the lowest inlier
    RMSE is kept. ``min_points``: fewest target points on the ICP grid; ``min_fitness``: the
    bound below which ``RegistrationFailed`` is raised; ``seed``: Open3D's first seed.
    """

    feature_voxel_mm: float = 0.25
    fpfh_radius_mm: float = 1.25
    ransac_distance_mm: float = 0.375
    hypotheses: int = 6
    ransac_iterations: int = 50_000
    ransac_confidence: float = 0.9999
    voxel_mm: float = 0.08
    max_correspondence_mm: float = 0.3
    icp_iterations: int = 60
    min_points: int = 200
    min_fitness: float = 0.5
    seed: int = 0


class GeometricIcp(Registrar):
    """The baseline: no semantics, geometry alone (Open3D's FPFH-RANSAC and ICP).

    A single RANSAC run is close to a coin toss between the right pose and one turned by
    180 deg about the dorsal axis (the vault is nearly symmetric front to back, and FPFH does
    not tell the two ends apart): on the 16 rendered scans 52 of 224 runs (seeds 0-5 at
    200 000 iterations, 0-7 at 50 000) came out turned. So, as is usual with RANSAC, several
    runs are made, each is refined by ICP, and the refined pose with the lowest inlier RMSE is
    kept. Fitness does not separate them (a turned vault still lies within 0.3 mm of the prior
    almost everywhere, and often covers more points); on every scan the turned pose's inlier
    RMSE was the higher, by 0.003-0.04 mm.
    """

    def __init__(self, config: GeometricIcpConfig) -> None:
        _positive(config, "feature_voxel_mm", "fpfh_radius_mm", "ransac_distance_mm", "voxel_mm")
        _positive(config, "max_correspondence_mm", "ransac_iterations", "icp_iterations")
        _positive(config, "hypotheses")
        self.config = config

    def register(self, anatomy: Anatomy, target: LabelledPointCloud[Mi]) -> RegistrationResult:
        t0 = time.perf_counter()
        c = self.config
        p_xyz, p_n = anatomy.surface.vertices.xyz, anatomy.surface.normals.uvw
        q_xyz, q_n = target.surface.points.xyz, target.surface.normals.uvw
        q_icp = voxel_pick(q_xyz, c.voxel_mm)
        if len(q_icp) < c.min_points:
            raise RegistrationFailed(
                f"geometric_icp: the target has {len(q_icp)} points on a {c.voxel_mm} mm grid, "
                f"fewer than min_points {c.min_points}"
            )
        p_icp = voxel_pick(p_xyz, c.voxel_mm)
        src = _cloud(q_xyz[q_icp], q_n[q_icp])
        dst = _cloud(p_xyz[p_icp], p_n[p_icp])
        refined = [
            self._refine(init, src, dst) for init in self._hypotheses(p_xyz, p_n, q_xyz, q_n)
        ]
        # Hypotheses that pass the fitness bound come first; among them the lowest RMSE.
        icp = min(refined, key=lambda r: (r.fitness < c.min_fitness, r.inlier_rmse))
        fitness, rmse = float(icp.fitness), float(icp.inlier_rmse)
        _check_fitness("geometric_icp", fitness, rmse, c.min_fitness)
        corr = np.asarray(icp.correspondence_set, dtype=np.int64).reshape(-1, 2)
        return _result(
            _as_matrix(icp.transformation), fitness, rmse, p_icp[corr[:, 1]], q_icp[corr[:, 0]], t0
        )

    def _hypotheses(
        self, p_xyz: FloatArray, p_n: FloatArray, q_xyz: FloatArray, q_n: FloatArray
    ) -> list[FloatArray]:
        """T_{Mi->Pri} of each RANSAC run that found consistent correspondences."""
        c = self.config
        p_f, q_f = voxel_pick(p_xyz, c.feature_voxel_mm), voxel_pick(q_xyz, c.feature_voxel_mm)
        src, dst = _cloud(q_xyz[q_f], q_n[q_f]), _cloud(p_xyz[p_f], p_n[p_f])
        feat_src, feat_dst = _reg.Feature(), _reg.Feature()
        feat_src.data = _fpfh(q_xyz[q_f], q_n[q_f], c.fpfh_radius_mm).T
        feat_dst.data = _fpfh(p_xyz[p_f], p_n[p_f], c.fpfh_radius_mm).T
        out: list[FloatArray] = []
        for k in range(c.hypotheses):
            o3d.utility.random.seed(c.seed + k)
            ransac = _reg.registration_ransac_based_on_feature_matching(
                src,
                dst,
                feat_src,
                feat_dst,
                True,
                c.ransac_distance_mm,
                _reg.TransformationEstimationPointToPoint(False),
                3,
                _checkers(c.ransac_distance_mm),
                _reg.RANSACConvergenceCriteria(c.ransac_iterations, c.ransac_confidence),
            )
            if ransac.fitness > 0.0:
                out.append(_as_matrix(ransac.transformation))
        if not out:
            raise RegistrationFailed("geometric_icp: RANSAC found no consistent correspondences")
        return out

    def _refine(self, init: FloatArray, src: Any, dst: Any) -> Any:
        """Open3D's point-to-plane ICP from ``init`` (T_{Mi->Pri}); its RegistrationResult."""
        c = self.config
        return _reg.registration_icp(
            src,
            dst,
            c.max_correspondence_mm,
            init,
            _reg.TransformationEstimationPointToPlane(),
            _reg.ICPConvergenceCriteria(1e-7, 1e-7, c.icp_iterations),
        )


# ---------------------------------------------------------------- semantic-guided ICP


@dataclass(frozen=True)
class SemanticIcpConfig:
    """Semantic RANSAC then class-restricted ICP (mm throughout).

    ``anchors``: prior landmark names the fit is anchored at (module docstring; the first
    two are used; "13" and "16" are Bregma and Lambda in the maga2017 numbering); ``()`` fits
    the whole view. ``anchor_sigma_mm``: the Gaussian weight's width around an anchor.
    ``start_ap_mm``, ``start_ml_mm``: extra ICP starts, shifted along the prior's
    anchor-to-anchor (AP) direction and across it (ML); each start is fitted on the
    ``start_voxel_mm`` grid and the best, by the anchor-weighted Tukey cost of width
    ``select_kernel_mm``, refined on ``voxel_mm``.

    ``init``: ``semantic`` matches FPFH descriptors only within the same class before
    RANSAC; ``fpfh`` is the baseline's class-blind RANSAC. ``method``: ``point_to_point``
    is eq. TpritoMi as written; ``point_to_plane`` measures each pair along the prior's
    normal. ``kernel_mm``: Tukey robust-kernel width (0: none). ``class_balanced``: weight
    each class by the inverse of its pair count so a thin suture band counts as much as a
    whole bone. ``min_class_points``: a class with fewer target points on the ICP grid is
    left out; ``min_classes``: fewer usable classes raise ``RegistrationFailed``. Fitness is
    the fraction of the target's points of the used classes with a *same-class* prior point
    within ``max_correspondence_mm``; the inlier RMSE is over those pairs. The other fields
    are as in ``GeometricIcpConfig``.
    """

    init: Literal["semantic", "fpfh"] = "semantic"
    method: Literal["point_to_point", "point_to_plane"] = "point_to_point"
    include_background: bool = False
    class_balanced: bool = True
    feature_voxel_mm: float = 0.25
    fpfh_radius_mm: float = 1.25
    ransac_distance_mm: float = 0.375
    ransac_iterations: int = 200_000
    ransac_confidence: float = 0.9999
    voxel_mm: float = 0.08
    max_correspondence_mm: float = 1.0
    kernel_mm: float = 0.5
    icp_iterations: int = 30
    tolerance_mm: float = 1e-6
    min_class_points: int = 20
    min_classes: int = 3
    min_fitness: float = 0.5
    seed: int = 0
    anchors: tuple[str, ...] = ("13", "16")
    anchor_sigma_mm: float = 2.0
    start_ap_mm: tuple[float, ...] = (-1.0, -0.5, 0.5, 1.0)
    start_ml_mm: tuple[float, ...] = (-0.5, 0.5)
    start_voxel_mm: float = 0.16
    start_iterations: int = 20
    start_tolerance_mm: float = 1e-3
    select_kernel_mm: float = 0.3


class SemanticIcp(Registrar):
    """The paper's anatomy-aware registration: correspondences only within a class."""

    def __init__(self, config: SemanticIcpConfig) -> None:
        _positive(config, "feature_voxel_mm", "fpfh_radius_mm", "ransac_distance_mm", "voxel_mm")
        _positive(config, "max_correspondence_mm", "ransac_iterations", "icp_iterations")
        if config.init not in ("semantic", "fpfh"):
            raise InputError(f"semantic_icp: init {config.init!r}; valid: semantic, fpfh")
        if config.method not in ("point_to_point", "point_to_plane"):
            raise InputError(
                f"semantic_icp: method {config.method!r}; valid: point_to_point, point_to_plane"
            )
        if config.min_classes < 1 or config.kernel_mm < 0:
            raise InputError("semantic_icp: min_classes must be >= 1 and kernel_mm >= 0")
        if config.anchors:
            _positive(config, "anchor_sigma_mm", "start_voxel_mm", "select_kernel_mm")
        self.config = config

    def register(self, anatomy: Anatomy, target: LabelledPointCloud[Mi]) -> RegistrationResult:
        t0 = time.perf_counter()
        c = self.config
        if target.scheme != anatomy.scheme:
            raise InputError(
                f"semantic_icp: the target's classes {target.scheme.names} are not the prior's "
                f"{anatomy.scheme.names}"
            )
        p_xyz, p_n = anatomy.surface.vertices.xyz, anatomy.surface.normals.uvw
        q_xyz, q_n = target.surface.points.xyz, target.surface.normals.uvw
        p_lab, q_lab = anatomy.labels, target.labels

        q_icp = voxel_pick(q_xyz, c.voxel_mm)
        counts = np.bincount(q_lab[q_icp], minlength=len(anatomy.scheme))
        prior_counts = np.bincount(p_lab, minlength=len(anatomy.scheme))
        first = 0 if c.include_background else 1
        classes = [
            k
            for k in range(first, len(anatomy.scheme))
            if counts[k] >= c.min_class_points and prior_counts[k] >= c.min_class_points
        ]
        if len(classes) < c.min_classes:
            seen = {anatomy.scheme.names[k]: int(counts[k]) for k in range(first, len(counts))}
            raise RegistrationFailed(
                f"semantic_icp: {len(classes)} class(es) with at least {c.min_class_points} "
                f"target points on a {c.voxel_mm} mm grid, fewer than min_classes "
                f"{c.min_classes}; target points per class: {seen}"
            )
        q_icp = q_icp[np.isin(q_lab[q_icp], classes)]

        anchors = [anatomy.landmarks[name] for name in c.anchors[:2]]  # InputError names them

        init = self._initialise(p_xyz, p_n, p_lab, q_xyz, q_n, q_lab, classes)

        p_icp = voxel_pick(p_xyz, c.voxel_mm)
        p_icp = p_icp[np.isin(p_lab[p_icp], classes)]
        if anchors:
            m = self._anchored(init, anchors, p_xyz, p_n, p_lab, q_xyz, q_lab, classes)
            m, pairs_p, pairs_q, fitness, rmse = self._icp(
                m, p_xyz[p_icp], p_n[p_icp], p_lab[p_icp], q_xyz[q_icp], q_lab[q_icp], classes,
                iterations=0,
            )  # fmt: skip
        else:
            m, pairs_p, pairs_q, fitness, rmse = self._icp(
                init, p_xyz[p_icp], p_n[p_icp], p_lab[p_icp], q_xyz[q_icp], q_lab[q_icp], classes
            )
        _check_fitness("semantic_icp", fitness, rmse, c.min_fitness)
        return _result(m, fitness, rmse, p_icp[pairs_p], q_icp[pairs_q], t0)

    def _initialise(
        self,
        p_xyz: FloatArray,
        p_n: FloatArray,
        p_lab: IntArray,
        q_xyz: FloatArray,
        q_n: FloatArray,
        q_lab: IntArray,
        classes: list[int],
    ) -> FloatArray:
        """T_{Mi->Pri} from RANSAC on the feature grid."""
        c = self.config
        p_f, q_f = voxel_pick(p_xyz, c.feature_voxel_mm), voxel_pick(q_xyz, c.feature_voxel_mm)
        p_f, q_f = p_f[np.isin(p_lab[p_f], classes)], q_f[np.isin(q_lab[q_f], classes)]
        src, dst = _cloud(q_xyz[q_f], q_n[q_f]), _cloud(p_xyz[p_f], p_n[p_f])
        fq = _fpfh(q_xyz[q_f], q_n[q_f], c.fpfh_radius_mm)
        fp = _fpfh(p_xyz[p_f], p_n[p_f], c.fpfh_radius_mm)
        estimation = _reg.TransformationEstimationPointToPoint(False)
        criteria = _reg.RANSACConvergenceCriteria(c.ransac_iterations, c.ransac_confidence)
        o3d.utility.random.seed(c.seed)
        if c.init == "fpfh":
            feat_src, feat_dst = _reg.Feature(), _reg.Feature()
            feat_src.data, feat_dst.data = fq.T, fp.T
            ransac = _reg.registration_ransac_based_on_feature_matching(
                src, dst, feat_src, feat_dst, True, c.ransac_distance_mm, estimation, 3,
                _checkers(c.ransac_distance_mm), criteria,
            )  # fmt: skip
        else:
            pairs = _class_feature_pairs(fq, q_lab[q_f], fp, p_lab[p_f], classes)
            if len(pairs) < 3:
                raise RegistrationFailed("semantic_icp: fewer than 3 class-consistent matches")
            ransac = _reg.registration_ransac_based_on_correspondence(
                src, dst, o3d.utility.Vector2iVector(pairs), c.ransac_distance_mm, estimation, 3,
                _checkers(c.ransac_distance_mm), criteria,
            )  # fmt: skip
        if ransac.fitness <= 0.0:
            raise RegistrationFailed("semantic_icp: RANSAC found no consistent correspondences")
        return _as_matrix(ransac.transformation)

    def _icp(
        self,
        init: FloatArray,
        p_xyz: FloatArray,
        p_n: FloatArray,
        p_lab: IntArray,
        q_xyz: FloatArray,
        q_lab: IntArray,
        classes: list[int],
        iterations: int | None = None,
    ) -> tuple[FloatArray, IntArray, IntArray, float, float]:
        """Class-restricted ICP from ``init`` (T_{Mi->Pri}) for ``iterations`` (default the
        config's; 0 only scores ``init``); returns the transform, the final pairs (indices
        into the given prior and target arrays), fitness and RMSE."""
        c = self.config
        fit = _ClassFit(p_xyz, p_n, p_lab, q_xyz, q_lab, classes, c)
        its = c.icp_iterations if iterations is None else iterations
        m = fit.run(init, its) if its else init
        m = _as_matrix(m)
        pi, qi, d = fit.pairs(m, c.max_correspondence_mm)
        fitness = len(pi) / len(q_xyz)
        rmse = float(np.sqrt(np.mean(d**2))) if len(d) else float("inf")
        return m, pi, qi, fitness, rmse

    def _anchored(
        self,
        init: FloatArray,
        anchors: list[FloatArray],
        p_xyz: FloatArray,
        p_n: FloatArray,
        p_lab: IntArray,
        q_xyz: FloatArray,
        q_lab: IntArray,
        classes: list[int],
    ) -> FloatArray:
        """T_{Mi->Pri} anchored at the first anchor and oriented along the first two."""
        c = self.config
        grids = {}
        for v in (c.start_voxel_mm, c.voxel_mm):
            pk, qk = voxel_pick(p_xyz, v), voxel_pick(q_xyz, v)
            pk, qk = pk[np.isin(p_lab[pk], classes)], qk[np.isin(q_lab[qk], classes)]
            grids[v] = _ClassFit(p_xyz[pk], p_n[pk], p_lab[pk], q_xyz[qk], q_lab[qk], classes, c)
        ap, ml = _shift_axes(anchors, p_xyz, p_n)
        shifts = [(0.0, 0.0)]
        shifts += [(a, 0.0) for a in c.start_ap_mm] + [(0.0, b) for b in c.start_ml_mm]
        fitted: list[FloatArray] = []
        start = init
        for anchor in anchors:
            best: tuple[float, FloatArray] | None = None
            for da, db in shifts:
                m0 = start.copy()
                m0[:3, 3] += da * ap + db * ml  # the target slid over the prior
                try:
                    m1 = grids[c.start_voxel_mm].run(
                        m0, c.start_iterations, anchor, c.start_tolerance_mm
                    )
                except RegistrationFailed:
                    continue
                cost = grids[c.start_voxel_mm].cost(m1, anchor)
                if best is None or cost < best[0]:
                    best = (cost, m1)
            if best is None:
                raise RegistrationFailed(
                    "semantic_icp: the anchored ICP lost its correspondences from every start"
                )
            m = _as_matrix(grids[c.voxel_mm].run(best[1], c.icp_iterations, anchor))
            fitted.append(m)
            start = m
        # Pri -> Mi of each fit; the first anchor's place and the anchors' direction.
        to_mi = [np.linalg.inv(m) for m in fitted]
        q0 = to_mi[0][:3, :3] @ anchors[0] + to_mi[0][:3, 3]
        rot = to_mi[0][:3, :3]
        if len(anchors) > 1:
            q1 = to_mi[1][:3, :3] @ anchors[1] + to_mi[1][:3, 3]
            rot = _rotation_between(rot @ (anchors[1] - anchors[0]), q1 - q0) @ rot
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = q0 - rot @ anchors[0]
        return _as_matrix(np.linalg.inv(out))


class _ClassFit:
    """Class-restricted, optionally anchor-weighted, ICP between fixed point sets."""

    def __init__(
        self,
        p_xyz: FloatArray,
        p_n: FloatArray,
        p_lab: IntArray,
        q_xyz: FloatArray,
        q_lab: IntArray,
        classes: list[int],
        config: SemanticIcpConfig,
    ) -> None:
        self.p_xyz, self.p_n, self.q_xyz, self.q_lab = p_xyz, p_n, q_xyz, q_lab
        self.c = config
        self.trees: dict[int, tuple[Any, IntArray]] = {}
        for k in classes:
            idx = np.flatnonzero(p_lab == k).astype(np.int64)
            self.trees[k] = (cKDTree(p_xyz[idx]), idx)
        self.groups = {k: np.flatnonzero(q_lab == k).astype(np.int64) for k in classes}

    def pairs(self, m: FloatArray, max_mm: float) -> tuple[IntArray, IntArray, FloatArray]:
        return _class_pairs(m, self.q_xyz, self.groups, self.trees, max_mm)

    def _anchor_weight(self, xyz: FloatArray, anchor: FloatArray | None) -> FloatArray:
        if anchor is None:
            return np.ones(len(xyz))
        d2 = np.sum((xyz - anchor) ** 2, axis=1)
        out: FloatArray = np.exp(-d2 / (2.0 * self.c.anchor_sigma_mm**2))
        return out

    def run(
        self,
        m: FloatArray,
        iterations: int,
        anchor: FloatArray | None = None,
        tolerance_mm: float | None = None,
    ) -> FloatArray:
        """ICP from ``m`` (T_{Mi->Pri}); weights: class balance x anchor x Tukey kernel."""
        c = self.c
        tol = c.tolerance_mm if tolerance_mm is None else tolerance_mm
        m = m.copy()
        for _ in range(iterations):
            pi, qi, _ = self.pairs(m, c.max_correspondence_mm)
            if len(pi) < 6:
                raise RegistrationFailed(
                    "semantic_icp: ICP lost its correspondences (fewer than 6 same-class pairs "
                    f"within {c.max_correspondence_mm} mm)"
                )
            src = self.q_xyz[qi] @ m[:3, :3].T + m[:3, 3]
            dst = self.p_xyz[pi]
            # Balance by pair counts, not by anchor weight: far classes must stay light.
            w = self._anchor_weight(dst, anchor)
            if c.class_balanced:
                lab = self.q_lab[qi]
                per = np.bincount(lab, minlength=int(lab.max()) + 1).astype(np.float64)
                w = w / per[lab]
            if c.method == "point_to_plane":
                r = np.einsum("ij,ij->i", src - dst, self.p_n[pi])
            else:
                r = np.linalg.norm(src - dst, axis=1)
            if c.kernel_mm > 0:
                w = w * np.where(np.abs(r) < c.kernel_mm, (1 - (r / c.kernel_mm) ** 2) ** 2, 0.0)
            if np.count_nonzero(w > 1e-12) < 6:
                raise RegistrationFailed("semantic_icp: the robust kernel rejected every pair")
            if c.method == "point_to_plane":
                step = _point_to_plane_step(src, dst, self.p_n[pi], w)
            else:
                step = _weighted_kabsch(src, dst, w)
            m = step @ m
            # The rotation counts as its displacement at 10 mm, about the size of a skull.
            moved = np.linalg.norm(step[:3, 3]) + np.linalg.norm(step[:3, :3] - np.eye(3)) * 10.0
            if moved < tol:
                break
        return m

    def cost(self, m: FloatArray, anchor: FloatArray | None) -> float:
        """Anchor-weighted, class-balanced mean Tukey loss (0: every point on a same-class
        prior point; 1: none within ``select_kernel_mm``)."""
        k_mm = self.c.select_kernel_mm
        moved = self.q_xyz @ m[:3, :3].T + m[:3, 3]
        num = den = 0.0
        for k, qk in self.groups.items():
            if len(qk) == 0:
                continue
            tree, _ = self.trees[k]
            d, _ = tree.query(moved[qk], distance_upper_bound=k_mm)
            u = np.where(np.isfinite(d), np.minimum(d / k_mm, 1.0), 1.0)
            rho = 1.0 - (1.0 - u**2) ** 3
            g = self._anchor_weight(moved[qk], anchor)
            scale = 1.0 / len(qk) if self.c.class_balanced else 1.0
            num += float(rho @ g) * scale
            den += float(g.sum()) * scale
        return num / den if den > 0 else 1.0


def _shift_axes(
    anchors: list[FloatArray], p_xyz: FloatArray, p_n: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Unit AP (anchor 1 -> anchor 0, in the surface's tangent plane) and ML directions of the
    prior at the first anchor; with one anchor, the prior frame's x and y in that plane."""
    near = np.linalg.norm(p_xyz - anchors[0], axis=1) < 1.0
    n = p_n[near].mean(axis=0) if near.any() else np.array([0.0, 0.0, 1.0])
    n = n / np.linalg.norm(n)
    ap = anchors[0] - anchors[1] if len(anchors) > 1 else np.array([0.0, 1.0, 0.0])
    ap = ap - (ap @ n) * n
    ap = ap / np.linalg.norm(ap)
    ml = np.cross(ap, n)
    return ap, ml


def _rotation_between(u: FloatArray, v: FloatArray) -> FloatArray:
    """The least rotation taking the direction of ``u`` onto that of ``v``."""
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    axis = np.cross(u, v)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3)
    out: FloatArray = Rotation.from_rotvec(axis / s * np.arctan2(s, float(u @ v))).as_matrix()
    return out


def _class_feature_pairs(
    fq: FloatArray, lq: IntArray, fp: FloatArray, lp: IntArray, classes: list[int]
) -> NDArray[np.int32]:
    """(M, 2) target/prior index pairs: each target point's nearest FPFH neighbour among the
    prior points of its own class, kept where that match is mutual."""
    out: list[NDArray[np.int64]] = []
    for k in classes:
        qk, pk = np.flatnonzero(lq == k), np.flatnonzero(lp == k)
        if len(qk) == 0 or len(pk) == 0:
            continue
        to_p = np.asarray(cKDTree(fp[pk]).query(fq[qk])[1], dtype=np.int64)
        to_q = np.asarray(cKDTree(fq[qk]).query(fp[pk])[1], dtype=np.int64)
        mutual = to_q[to_p] == np.arange(len(qk))
        out.append(np.column_stack([qk[mutual], pk[to_p[mutual]]]))
    if not out:
        return np.zeros((0, 2), dtype=np.int32)
    return np.concatenate(out).astype(np.int32)


def _class_pairs(
    m: FloatArray,
    q_xyz: FloatArray,
    groups: dict[int, IntArray],
    trees: dict[int, tuple[Any, IntArray]],
    max_mm: float,
) -> tuple[IntArray, IntArray, FloatArray]:
    """Same-class nearest prior point of every target point within ``max_mm``: prior
    indices, target indices, distances."""
    moved = q_xyz @ m[:3, :3].T + m[:3, 3]
    ps, qs, ds = [], [], []
    for k, qk in groups.items():
        tree, pk = trees[k]
        d, j = tree.query(moved[qk], distance_upper_bound=max_mm)
        ok = np.isfinite(d)
        ps.append(pk[j[ok]])
        qs.append(qk[ok])
        ds.append(d[ok])
    return (
        np.concatenate(ps).astype(np.int64),
        np.concatenate(qs).astype(np.int64),
        np.concatenate(ds).astype(np.float64),
    )


def _weighted_kabsch(src: FloatArray, dst: FloatArray, w: FloatArray) -> FloatArray:
    """The rigid motion minimising sum w_i ||dst_i - (R src_i + t)||^2 (closed form)."""
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    h = (src - cs).T @ ((dst - cd) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = cd - rot @ cs
    return out


def _point_to_plane_step(
    src: FloatArray, dst: FloatArray, n: FloatArray, w: FloatArray
) -> FloatArray:
    """One Gauss-Newton step of sum w_i (n_i . (R src_i + t - dst_i))^2, small-angle R."""
    a = np.column_stack([np.cross(src, n), n])
    b = -np.einsum("ij,ij->i", src - dst, n)
    aw = a * w[:, None]
    x = np.linalg.lstsq(aw.T @ a, aw.T @ b, rcond=None)[0]
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
    out[:3, 3] = x[3:]
    return out


def _positive(config: object, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        if not value > 0:
            raise InputError(f"{type(config).__name__}.{name} must be > 0, got {value!r}")


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            Registrar,
            "semantic_icp",
            SemanticIcp,
            SemanticIcpConfig,
            "Anatomy-aware registration: class-consistent RANSAC, then same-class ICP.",
        ),
        ComponentSpec(
            Registrar,
            "geometric_icp",
            GeometricIcp,
            GeometricIcpConfig,
            "Baseline registration: FPFH-RANSAC and point-to-plane ICP, no semantics.",
        ),
    ]
