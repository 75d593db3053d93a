"""Immutable value types that flow through a procedure.

Every array is read-only and shape-checked on construction. Lengths in mm, forces in N,
stiffness in N/mm, time in s. Frame-tagged values carry their frame as a type parameter.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Generic

import numpy as np
from numpy.typing import NDArray

from biomill_core.arrays import FloatArray, IntArray, frozen
from biomill_core.errors import InputError
from biomill_core.frames import A, B, CamRight, F, Link, Mi, Pri, R, Tool
from biomill_core.geometry import Directions, Points, Transform

# ---------------------------------------------------------------- point sets and surfaces


@dataclass(frozen=True)
class LabelScheme:
    """The semantic classes L shared by a prior and every segmenter used with it.

    Index 0 is always ``background`` (unlabelled); the class of a label is ``names[label]``.
    """

    names: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.names or self.names[0] != "background":
            raise InputError("LabelScheme: names[0] must be 'background'")
        if len(set(self.names)) != len(self.names):
            raise InputError(f"LabelScheme: duplicate class names in {self.names}")

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"unknown class {name!r}; valid: {', '.join(self.names)}") from None

    def __len__(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class PointCloud(Generic[F]):
    """An unordered cloud of N points in frame F. ``points``: (N, 3) mm."""

    points: Points[F]

    @property
    def frame(self) -> type[F]:
        return self.points.frame

    def transformed(self, t: Transform[F, B]) -> PointCloud[B]:
        return PointCloud(t.apply(self.points))


@dataclass(frozen=True)
class SurfaceMap(Generic[F]):
    """X_surf = {(q_i, n_i)}: K surface points with unit normals (the paper's eq. smi).

    ``points`` (K, 3) mm and ``normals`` (K, 3); normals point out of the structure,
    towards the camera for a reconstructed surface.
    """

    points: Points[F]
    normals: Directions[F]

    def __post_init__(self) -> None:
        if len(self.points) != len(self.normals) or self.points.frame is not self.normals.frame:
            raise InputError("SurfaceMap: points and normals must match in length and frame")

    @property
    def frame(self) -> type[F]:
        return self.points.frame

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, t: Transform[F, B]) -> SurfaceMap[B]:
        return SurfaceMap(t.apply(self.points), t.rotate(self.normals))


@dataclass(frozen=True)
class LabelledPointCloud(Generic[F]):
    """A surface map whose points carry a class of ``scheme`` each. ``labels``: (K,) int."""

    surface: SurfaceMap[F]
    labels: IntArray
    scheme: LabelScheme

    def __post_init__(self) -> None:
        lab = frozen(self.labels, shape=(len(self.surface),), dtype=np.int64, what="labels")
        if lab.size and (lab.min() < 0 or lab.max() >= len(self.scheme)):
            raise InputError(f"labels: values must lie in 0..{len(self.scheme) - 1}")
        object.__setattr__(self, "labels", lab)

    @property
    def frame(self) -> type[F]:
        return self.surface.frame

    def counts(self) -> dict[str, int]:
        """Number of points of each class, by name."""
        hist = np.bincount(self.labels, minlength=len(self.scheme))
        return {n: int(c) for n, c in zip(self.scheme.names, hist, strict=True)}


@dataclass(frozen=True)
class TriangleMesh(Generic[F]):
    """A triangle mesh in frame F: ``vertices`` (V, 3) mm, ``faces`` (T, 3) vertex indices,
    ``normals`` (V, 3) outward unit vertex normals."""

    vertices: Points[F]
    faces: IntArray
    normals: Directions[F]

    def __post_init__(self) -> None:
        faces = frozen(self.faces, shape=(None, 3), dtype=np.int64, what="TriangleMesh.faces")
        if faces.size and (faces.min() < 0 or faces.max() >= len(self.vertices)):
            raise InputError("TriangleMesh.faces: index out of range of vertices")
        if len(self.normals) != len(self.vertices):
            raise InputError("TriangleMesh: one normal per vertex is required")
        object.__setattr__(self, "faces", faces)

    @property
    def frame(self) -> type[F]:
        return self.vertices.frame

    def __len__(self) -> int:
        return len(self.vertices)


@dataclass(frozen=True)
class Landmarks(Generic[F]):
    """Named anatomical landmarks in frame F: ``names`` (L,) and ``points`` (L, 3) mm."""

    names: tuple[str, ...]
    points: Points[F]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.points):
            raise InputError("Landmarks: one name per point is required")

    def __getitem__(self, name: str) -> FloatArray:
        try:
            row: FloatArray = self.points.xyz[self.names.index(name)]
        except ValueError:
            raise InputError(f"unknown landmark {name!r}; valid: {', '.join(self.names)}") from None
        return row


# ---------------------------------------------------------------- the anatomical prior


@dataclass(frozen=True)
class Anatomy:
    """A = {S, D, L}: population-level anatomical information in {Pri} (the paper's eq. ASDL).

    ``surface`` is S; ``thickness_mm`` (V,) is D sampled at S's vertices, the structure's
    thickness from the outer surface to the inner boundary along the inward normal;
    ``labels`` (V,) with ``scheme`` is L; ``landmarks`` are named points on S.
    ``thickness_max_mm`` (V,), when given, is the largest thickness the prior has seen at each
    vertex (a population's), >= D; D is then the smallest. None: D is the only figure.
    """

    name: str
    surface: TriangleMesh[Pri]
    thickness_mm: FloatArray
    labels: IntArray
    scheme: LabelScheme
    landmarks: Landmarks[Pri]
    thickness_max_mm: FloatArray | None = None

    def __post_init__(self) -> None:
        n = len(self.surface)
        d = frozen(self.thickness_mm, shape=(n,), what="thickness_mm")
        object.__setattr__(self, "thickness_mm", d)
        if self.thickness_max_mm is not None:
            hi = frozen(self.thickness_max_mm, shape=(n,), what="thickness_max_mm")
            if np.any(hi < d):
                raise InputError("Anatomy.thickness_max_mm: below thickness_mm at some vertex")
            object.__setattr__(self, "thickness_max_mm", hi)
        lab = frozen(self.labels, shape=(n,), dtype=np.int64, what="Anatomy.labels")
        if lab.size and (lab.min() < 0 or lab.max() >= len(self.scheme)):
            raise InputError("Anatomy.labels: values outside the label scheme")
        object.__setattr__(self, "labels", lab)


@dataclass(frozen=True)
class MillingPath(Generic[F]):
    """An ordered path of N points with unit surface normals in frame F.

    ``closed`` says whether the last point connects back to the first.
    """

    points: Points[F]
    normals: Directions[F]
    closed: bool

    def __post_init__(self) -> None:
        if len(self.points) != len(self.normals) or self.points.frame is not self.normals.frame:
            raise InputError("MillingPath: points and normals must match in length and frame")
        if len(self.points) < 2:
            raise InputError("MillingPath: at least 2 points are required")

    @property
    def frame(self) -> type[F]:
        return self.points.frame

    def __len__(self) -> int:
        return len(self.points)

    def transformed(self, t: Transform[F, B]) -> MillingPath[B]:
        return MillingPath(t.apply(self.points), t.rotate(self.normals), self.closed)


@dataclass(frozen=True)
class DepthProfile:
    """Depths d (N,) in mm along a milling path, one per path point, measured along -n."""

    depths_mm: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "depths_mm", frozen(self.depths_mm, shape=(None,), what="depths_mm")
        )

    def __len__(self) -> int:
        return int(self.depths_mm.shape[0])


@dataclass(frozen=True)
class TaskConstraint:
    """T = {P, D_P}: the contour P on S in {Pri} and the prior thickness D_P along it.

    ``regions`` optionally names subsets of path indices that the task treats specially
    (for example ``suture`` for the cross-suture cranial window). ``thickness_max`` is the
    largest thickness the prior admits along P (``Anatomy.thickness_max_mm``), None: D_P.
    """

    contour: MillingPath[Pri]
    thickness: DepthProfile
    regions: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    thickness_max: DepthProfile | None = None

    def __post_init__(self) -> None:
        if len(self.contour) != len(self.thickness):
            raise InputError("TaskConstraint: D_P needs one thickness per contour point")
        if self.thickness_max is not None and len(self.thickness_max) != len(self.thickness):
            raise InputError("TaskConstraint: thickness_max needs one value per contour point")


@dataclass(frozen=True)
class AnatomicalPrior:
    """P_prior = {A, T}: anatomy and the task's milling constraint, both in {Pri}."""

    anatomy: Anatomy
    task: TaskConstraint


# ---------------------------------------------------------------- sensing


@dataclass(frozen=True)
class Image:
    """An 8-bit image: ``pixels`` (H, W, 3) RGB or (H, W) grey."""

    pixels: np.ndarray

    def __post_init__(self) -> None:
        px = np.asarray(self.pixels)
        if px.dtype != np.uint8 or px.ndim not in (2, 3) or (px.ndim == 3 and px.shape[2] != 3):
            raise InputError(
                f"Image: expected uint8 (H, W) or (H, W, 3), got {px.dtype} {px.shape}"
            )
        px = px.copy()
        px.setflags(write=False)
        object.__setattr__(self, "pixels", px)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.pixels.shape[1]), int(self.pixels.shape[0])


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole model with OpenCV's 5-term distortion: ``k`` (3, 3) px, ``dist`` (5,)."""

    k: FloatArray
    dist: FloatArray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "k", frozen(self.k, shape=(3, 3), what="intrinsics k"))
        object.__setattr__(self, "dist", frozen(self.dist, shape=(5,), what="intrinsics dist"))


@dataclass(frozen=True)
class StereoCalibration:
    """A stereo rig's calibration as a lab obtains it, with {Mi} = the left camera frame.

    ``right_from_left`` maps left-camera coordinates to the right camera's;
    ``reprojection_px`` is the calibration's RMS reprojection error.
    """

    left: CameraIntrinsics
    right: CameraIntrinsics
    right_from_left: Transform[Mi, CamRight]
    reprojection_px: float


@dataclass(frozen=True)
class StereoPair:
    """A synchronised pair of images and the time they were taken (s)."""

    left: Image
    right: Image
    time_s: float


@dataclass(frozen=True)
class LabelMask:
    """A per-pixel class mask of the left image: ``labels`` (H, W) int of ``scheme``."""

    labels: IntArray
    scheme: LabelScheme

    def __post_init__(self) -> None:
        lab = frozen(self.labels, shape=(None, None), dtype=np.int64, what="LabelMask.labels")
        if lab.size and (lab.min() < 0 or lab.max() >= len(self.scheme)):
            raise InputError("LabelMask.labels: values outside the label scheme")
        object.__setattr__(self, "labels", lab)


@dataclass(frozen=True)
class ToolTipDetection:
    """The drill tip found in one image: ``pixel`` (u, v) and a confidence in [0, 1]."""

    pixel: tuple[float, float]
    confidence: float


@dataclass(frozen=True)
class Wrench:
    """One 6-axis F/T reading in {Tool}: ``force_n`` (3,), ``torque_nmm`` (3,) at ``time_s``.

    The wrench is the external load on the tool at the burr centre (gravity and the sensor
    bias removed). {Tool} z points out of the tool along the drill axis, so pressing the
    burr onto a surface reads a negative ``force_n[2]``.
    """

    force_n: FloatArray
    torque_nmm: FloatArray
    time_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "force_n", frozen(self.force_n, shape=(3,), what="force_n"))
        object.__setattr__(
            self, "torque_nmm", frozen(self.torque_nmm, shape=(3,), what="torque_nmm")
        )
        if not np.isfinite(self.time_s):
            raise InputError("Wrench.time_s: must be finite")


@dataclass(frozen=True)
class TipTrace:
    """Where the joint encoders put the burr centre, one sample per control period:
    ``points`` (n,) in {R} at ``time_s`` (n,), oldest first. It includes the servo's yield
    to the load (a position servo's tracking error), not what the encoders cannot see."""

    time_s: FloatArray
    points: Points[R]

    def __post_init__(self) -> None:
        t = frozen(self.time_s, shape=(len(self.points),), what="TipTrace.time_s")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
            raise InputError("TipTrace.time_s: must be finite and non-decreasing")
        object.__setattr__(self, "time_s", t)


# ---------------------------------------------------------------- boundary perception


@dataclass(frozen=True)
class ProbeResponse:
    """One controlled probe: axial force (M,) N against displacement past contact (M,) mm.

    ``location`` is the contact point p_con in {R} (one point), ``normal`` the surface normal
    there, and ``path_index`` the milling-path point the probe belongs to.
    """

    location: Points[R]
    normal: Directions[R]
    displacement_mm: FloatArray
    force_n: FloatArray
    path_index: int

    def __post_init__(self) -> None:
        d = frozen(self.displacement_mm, shape=(None,), what="probe displacement_mm")
        f = frozen(self.force_n, shape=(d.shape[0],), what="probe force_n")
        if len(self.location) != 1 or len(self.normal) != 1:
            raise InputError("ProbeResponse: location and normal hold exactly one point each")
        object.__setattr__(self, "displacement_mm", d)
        object.__setattr__(self, "force_n", f)


@dataclass(frozen=True)
class MillingSample:
    """The F/T reading taken while the spinning burr passed milling-path point
    ``path_index`` in milling pass ``pass_index`` (0, 1, ... in the order milled): the
    evidence of passive boundary perception."""

    path_index: int
    pass_index: int
    wrench: Wrench

    def __post_init__(self) -> None:
        if self.path_index < 0 or self.pass_index < 0:
            raise InputError("MillingSample: path_index and pass_index must be >= 0")


@dataclass(frozen=True)
class BoundaryEstimate:
    """Gamma_i (N_p,) in [0, 1] per probe, Gamma_trans (eq. gammatrans) and sigma_b (eq. sigmab).

    ``path_indices`` (N_p,) ties each Gamma_i to its milling-path point.
    """

    gamma_i: FloatArray
    gamma_trans: float
    sigma_b: float
    path_indices: IntArray

    def __post_init__(self) -> None:
        g = frozen(self.gamma_i, shape=(None,), what="gamma_i")
        if g.size and (g.min() < 0.0 or g.max() > 1.0):
            raise InputError("gamma_i: values must lie in [0, 1]")
        idx = frozen(self.path_indices, shape=(g.shape[0],), dtype=np.int64, what="path_indices")
        object.__setattr__(self, "gamma_i", g)
        object.__setattr__(self, "path_indices", idx)


@dataclass(frozen=True)
class UncertaintyWeights:
    """w_g, w_d, w_b of eq. Uk."""

    w_g: float
    w_d: float
    w_b: float


@dataclass(frozen=True)
class Uncertainty:
    """U = {sigma_g, sigma_d, sigma_b} (normalised) and the index U_k of eq. Uk.

    ``sigma_b`` is None until the first boundary perception; U_k then omits its term.
    """

    sigma_g: float
    sigma_d: float
    sigma_b: float | None
    weights: UncertaintyWeights

    @property
    def u_k(self) -> float:
        w = self.weights
        u = w.w_g * self.sigma_g + w.w_d * self.sigma_d
        return u if self.sigma_b is None else u + w.w_b * self.sigma_b


# ---------------------------------------------------------------- result objects


@dataclass(frozen=True)
class RegistrationResult:
    """T_{Pri->Mi} with its quality: fitness (inlier fraction), inlier RMSE (mm),
    ``correspondences`` (M, 2) prior/target index pairs, and the time taken (s)."""

    transform: Transform[Pri, Mi]
    fitness: float
    inlier_rmse_mm: float
    correspondences: IntArray
    seconds: float

    def __post_init__(self) -> None:
        object.__setattr__(
            self,
            "correspondences",
            frozen(self.correspondences, shape=(None, 2), dtype=np.int64, what="correspondences"),
        )


@dataclass(frozen=True)
class CalibrationResult:
    """T_{Mi->R} with its residuals (K,) mm at the points used, and the time taken (s)."""

    transform: Transform[Mi, R]
    residuals_mm: FloatArray
    seconds: float

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "residuals_mm", frozen(self.residuals_mm, shape=(None,), what="residuals_mm")
        )


def geometric_error_mm(reg: RegistrationResult, cal: CalibrationResult) -> float:
    """The residual geometric error behind sigma_g (paper Sec. III, V-A): the registration's
    inlier RMSE (the prior against the reconstructed target) and the calibration's RMS
    residual (the target against the robot), taken as independent. Neither stage re-estimates
    later, so it stays constant through the run, as the paper's sigma_g does."""
    r = cal.residuals_mm
    cal_rms = float(np.sqrt(np.mean(r**2))) if r.size else 0.0
    return float(np.hypot(reg.inlier_rmse_mm, cal_rms))


@dataclass(frozen=True)
class MillingPlan:
    """The open-loop plan in {R} (paper Sec. IV-E).

    ``surface_path`` is P_surf^{R} with outward normals; ``start_path`` is P_start, offset
    by r_d + Delta d_s along n; ``thickness`` is D_P; ``tau_open`` (S, 3) mm are the burr-centre
    samples of the interpolated trajectory and ``tau_index`` (S,) the path point each sample
    belongs to. ``burr_radius_mm`` is r_d and ``safety_mm`` Delta d_s. ``tau_layer`` (S,)
    gives each sample's layer j = 0..M (0 = P_start, M = P_target) and ``layer_depths_mm``
    (M + 1, N) the depth each layer reaches at each path point; ``initial_margin_mm`` is
    Delta d_p^0. ``geometric_error_mm`` is the
    run's estimate of the residual registration and calibration error (for sigma_g); the run
    loop sets it from both stages' results (``geometric_error_mm``).
    ``regions`` are the task's named subsets of path indices (``TaskConstraint.regions``),
    carried so that a controller can treat them apart (the cross-suture procedure).
    ``thickness_max`` is ``TaskConstraint.thickness_max``: what bounds a controller's depth.

    Depth convention: a depth d at path point i puts the burr's lowest point d below the
    surface along -n, i.e. the burr centre at p_surf + (r_d - d) n (see ``burr_centres``).
    """

    surface_path: MillingPath[R]
    start_path: MillingPath[R]
    thickness: DepthProfile
    tau_open: Points[R]
    tau_index: IntArray
    burr_radius_mm: float = 0.5
    safety_mm: float = 0.0
    tau_layer: IntArray | None = None
    layer_depths_mm: FloatArray | None = None
    initial_margin_mm: float = 0.0
    geometric_error_mm: float = 0.0
    regions: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    thickness_max: DepthProfile | None = None

    def __post_init__(self) -> None:
        n_path = len(self.surface_path)
        for name, idx in self.regions.items():
            if any(not 0 <= i < n_path for i in idx):
                raise InputError(f"MillingPlan: region {name!r} names a point off the path")
        s = len(self.tau_open)
        object.__setattr__(
            self,
            "tau_index",
            frozen(self.tau_index, shape=(s,), dtype=np.int64, what="tau_index"),
        )
        if (self.tau_layer is None) != (self.layer_depths_mm is None):
            raise InputError("MillingPlan: tau_layer and layer_depths_mm come together")
        if self.tau_layer is not None and self.layer_depths_mm is not None:
            n = len(self.surface_path)
            depths = frozen(self.layer_depths_mm, shape=(None, n), what="layer_depths_mm")
            layer = frozen(self.tau_layer, shape=(s,), dtype=np.int64, what="tau_layer")
            if layer.size and (layer.min() < 0 or layer.max() >= depths.shape[0]):
                raise InputError("MillingPlan: tau_layer refers to a layer that does not exist")
            object.__setattr__(self, "tau_layer", layer)
            object.__setattr__(self, "layer_depths_mm", depths)
        if self.thickness_max is not None and len(self.thickness_max) != n_path:
            raise InputError("MillingPlan: thickness_max needs one value per path point")

    @property
    def thickness_bound(self) -> DepthProfile:
        """The largest thickness the prior admits per point: ``thickness_max``, else D_P."""
        return self.thickness if self.thickness_max is None else self.thickness_max

    def burr_centres(self, depth: DepthProfile) -> Points[R]:
        """Burr-centre positions that mill ``depth`` (one per path point) below the surface."""
        if len(depth) != len(self.surface_path):
            raise InputError("burr_centres: one depth per path point is required")
        p = self.surface_path.points.xyz
        n = self.surface_path.normals.uvw
        offset = self.burr_radius_mm - depth.depths_mm
        return Points(R, p + offset[:, None] * n)


# ---------------------------------------------------------------- a rig's buffers, for recordings


@dataclass(frozen=True)
class BodyGeometry:
    """One rigid body of the rig as drawn: ``mesh`` in the body's own frame {Link} (mm),
    its colour ``rgba`` in [0, 1], its ``pose`` T_{Link->R} when asked (bodies not
    ``moving`` keep it; the others are posed over time by a ``RigTrace``)."""

    name: str
    mesh: TriangleMesh[Link]
    rgba: tuple[float, float, float, float]
    moving: bool
    pose: Transform[Link, R]


@dataclass(frozen=True)
class PoseTrack(Generic[A, B]):
    """T_{A->B} over time: ``matrices`` (n, 4, 4) homogeneous (mm) at ``time_s`` (n,)."""

    source: type[A]
    target: type[B]
    time_s: FloatArray
    matrices: FloatArray

    def __post_init__(self) -> None:
        n = len(self.time_s)
        t = frozen(self.time_s, shape=(n,), what="PoseTrack.time_s")
        if np.any(np.diff(t) < 0):
            raise InputError("PoseTrack.time_s: must be non-decreasing")
        m = frozen(self.matrices, shape=(n, 4, 4), what="PoseTrack.matrices")
        rot = m[:, :3, :3]
        if n and not np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-6):
            raise InputError("PoseTrack.matrices: a rotation block is not a rotation")
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "matrices", m)

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def every(self, n: int) -> PoseTrack[A, B]:
        """Every n-th pose (the first kept)."""
        return PoseTrack(self.source, self.target, self.time_s[::n], self.matrices[::n])


@dataclass(frozen=True)
class RigTrace:
    """What the rig's drivers buffered over a span, sampled every few control periods,
    oldest first: the tared F/T reading in {Tool} (``force_n``, ``torque_nmm`` (n, 3)),
    whether the spindle ran, the tool pose from the encoders, and the poses of the rig's
    moving bodies by name (as its geometry names them)."""

    time_s: FloatArray
    force_n: FloatArray
    torque_nmm: FloatArray
    spindle: NDArray[np.bool_]
    tool: PoseTrack[Tool, R]
    bodies: Mapping[str, PoseTrack[Link, R]]

    def __post_init__(self) -> None:
        n = len(self.time_s)
        t = frozen(self.time_s, shape=(n,), what="RigTrace.time_s")
        object.__setattr__(self, "time_s", t)
        for name in ("force_n", "torque_nmm"):
            arr = frozen(getattr(self, name), shape=(n, 3), what=f"RigTrace.{name}")
            object.__setattr__(self, name, arr)
        spin = frozen(self.spindle, shape=(n,), dtype=np.bool_, what="RigTrace.spindle")
        object.__setattr__(self, "spindle", spin)
        if len(self.tool) != n:
            raise InputError("RigTrace.tool: one pose per sample is required")

    def __len__(self) -> int:
        return int(self.time_s.shape[0])
