"""Test doubles: a scripted rig and minimal components, for testing the kernel alone.

They live in tests/ only; nothing here is registered as a plugin of the installed package.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec, NoConfig
from biomill_core.context import ControlContext, MillingState
from biomill_core.frames import CamRight, Link, Mi, Pri, R, Tool
from biomill_core.geometry import Directions, Points, Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import (
    Arm,
    Backend,
    BoundaryPerceiver,
    Calibrator,
    ForceTorqueSensor,
    MillingController,
    PriorSource,
    Recorder,
    Registrar,
    Rig,
    Segmenter,
    Spindle,
    StereoCamera,
    SurfaceReconstructor,
    Task,
    Telemetry,
    ToolTipDetector,
    TrajectoryOptimiser,
)
from biomill_core.values import (
    Anatomy,
    BodyGeometry,
    BoundaryEstimate,
    CalibrationResult,
    CameraIntrinsics,
    DepthProfile,
    Image,
    LabelledPointCloud,
    LabelMask,
    LabelScheme,
    Landmarks,
    MillingPath,
    MillingPlan,
    MillingSample,
    PoseTrack,
    ProbeResponse,
    RegistrationResult,
    RigTrace,
    StereoCalibration,
    StereoPair,
    SurfaceMap,
    TaskConstraint,
    TipTrace,
    ToolTipDetection,
    TriangleMesh,
    Wrench,
)

SCHEME = LabelScheme(("background", "shell"))
EVENTS: list[str] = []  # what the doubles did, in order


class FakeArm(Arm):
    def __init__(self) -> None:
        self._tip = np.zeros(3)

    def tip(self) -> Points[R]:
        return Points(R, self._tip[None])

    def pose(self) -> Transform[Tool, R]:
        return Transform(
            Tool, R, np.diag([1.0, -1.0, -1.0, 1.0]) + np.c_[np.zeros((4, 3)), [*self._tip, 0.0]]
        )

    def follow(
        self,
        path: Points[R],
        speed_mm_s: float,
        max_force_n: float = math.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        EVENTS.append(f"follow {len(path)}")
        self._tip = path.xyz[-1].copy()

    def retract(self) -> None:
        EVENTS.append("retract")

    def stream(self, since_s: float) -> TipTrace:
        return TipTrace(np.zeros(1), self.tip())


class FakeFT(ForceTorqueSensor):
    def read(self) -> Wrench:
        return Wrench(np.zeros(3), np.zeros(3), 0.0)

    def stream(self, since_s: float) -> list[Wrench]:
        return [self.read()]


class FakeCamera(StereoCamera):
    def capture(self) -> StereoPair:
        texture = np.random.default_rng(0).integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
        return StereoPair(Image(texture[0]), Image(texture[1]), 0.0)

    def calibration(self) -> StereoCalibration:
        k = np.array([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]])
        cam = CameraIntrinsics(k, np.zeros(5), 8, 8)
        return StereoCalibration(cam, cam, Transform.identity(Mi, CamRight), 0.1)


class FakeSpindle(Spindle):
    def __init__(self) -> None:
        self._on = False

    def set_running(self, on: bool) -> None:
        EVENTS.append(f"spindle {'on' if on else 'off'}")
        self._on = on

    @property
    def running(self) -> bool:
        return self._on


class FakeRig(Rig):
    def __init__(self) -> None:
        self._arm, self._ft, self._cam, self._sp = FakeArm(), FakeFT(), FakeCamera(), FakeSpindle()
        self.t = 0.0

    @property
    def arm(self) -> Arm:
        return self._arm

    @property
    def force_torque(self) -> ForceTorqueSensor:
        return self._ft

    @property
    def camera(self) -> StereoCamera:
        return self._cam

    @property
    def spindle(self) -> Spindle:
        return self._sp

    def now_s(self) -> float:
        return self.t

    def close(self) -> None:
        EVENTS.append("close")


class TracedArm(FakeArm):
    """Each move takes one rig second and leaves ten buffered samples along it."""

    def __init__(self, rig: TelemetryRig) -> None:
        super().__init__()
        self._rig = rig

    def follow(
        self,
        path: Points[R],
        speed_mm_s: float,
        max_force_n: float = math.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        start = self._tip.copy()
        super().follow(path, speed_mm_s, max_force_n)
        rig = self._rig
        for i in range(1, 11):
            rig.t += 0.1
            rig.samples.append((rig.t, start + (self._tip - start) * i / 10, rig.spindle.running))


class TelemetryRig(FakeRig, Telemetry):
    """A scripted rig that also reports its buffers: one box-shaped arm link at the tool."""

    def __init__(self) -> None:
        super().__init__()
        self._arm = TracedArm(self)
        self.samples: list[tuple[float, np.ndarray, bool]] = []

    def geometry(self) -> tuple[BodyGeometry, ...]:
        xyz = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
        faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5]])
        mesh = TriangleMesh(Points(Link, xyz), faces, Directions(Link, xyz - 0.5))
        base = Transform.identity(Link, R)
        return (
            BodyGeometry("base", mesh, (0.5, 0.5, 0.5, 1.0), False, base),
            BodyGeometry("link", mesh, (1.0, 0.0, 1.0, 1.0), True, base),  # magenta: findable
        )

    def trace(self, since_s: float, period_s: float) -> RigTrace:
        rows = [r for r in self.samples if r[0] > since_s]
        t = np.array([r[0] for r in rows])
        m = np.tile(np.eye(4), (len(rows), 1, 1))
        if rows:
            m[:, :3, 3] = np.array([r[1] for r in rows])
        force = np.zeros((len(rows), 3))
        force[:, 2] = -np.array([float(r[2]) for r in rows])  # 1 N thrust while spinning
        return RigTrace(
            t,
            force,
            np.zeros((len(rows), 3)),
            np.array([r[2] for r in rows], dtype=bool),
            PoseTrack(Tool, R, t, m),
            {"link": PoseTrack(Link, R, t, m)},
        )


class FakeBackend(Backend):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def connect(self, specimen: str, seed: int) -> Rig:
        EVENTS.append(f"connect {specimen} {seed}")
        return TelemetryRig()


def flat_anatomy() -> Anatomy:
    xy = np.array([[x, y] for x in range(3) for y in range(3)], float)
    v = Points(Pri, np.c_[xy, np.zeros(9)])
    faces = np.array([[0, 1, 3], [1, 4, 3]])
    n = Directions(Pri, np.tile([0.0, 0.0, 1.0], (9, 1)))
    lm = Landmarks(("centre",), Points(Pri, [[1.0, 1.0, 0.0]]))
    return Anatomy(
        "flat", TriangleMesh(v, faces, n), np.full(9, 0.3), np.ones(9, np.int64), SCHEME, lm
    )


class FlatPrior(PriorSource):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def load(self) -> Anatomy:
        EVENTS.append("prior")
        return flat_anatomy()


@dataclass(frozen=True)
class SquareConfig:
    side_mm: float = 1.0

    def __post_init__(self) -> None:
        if not 0.1 <= self.side_mm <= 4.0:
            raise ValueError(f"side_mm must lie in 0.1-4.0 mm, got {self.side_mm}")


class SquareTask(Task):
    def __init__(self, config: SquareConfig) -> None:
        self.config = config

    @property
    def specimen(self) -> str:
        return "egg"

    def default_components(self) -> Mapping[str, str]:
        return {
            r: "fake"
            for r in (
                "prior",
                "reconstructor",
                "segmenter",
                "registrar",
                "detector",
                "calibrator",
                "trajectory",
                "perceiver",
                "controller",
            )
        } | {"backend": "fake"}

    def constraint(self, anatomy: Anatomy) -> TaskConstraint:
        s = self.config.side_mm
        pts = np.array([[0, 0, 0], [s, 0, 0], [s, s, 0], [0, s, 0]], float) + 0.5
        n = np.tile([0.0, 0.0, 1.0], (4, 1))
        path = MillingPath(Points(Pri, pts), Directions(Pri, n), closed=True)
        return TaskConstraint(path, DepthProfile(np.full(4, 0.3)))


class FakeReconstructor(SurfaceReconstructor):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def reconstruct(self, pair: StereoPair, calibration: StereoCalibration) -> SurfaceMap[Mi]:
        EVENTS.append("reconstruct")
        pts = np.array([[0.0, 0.0, 5.0], [0.1, 0.0, 5.0]])
        return SurfaceMap(Points(Mi, pts), Directions(Mi, np.tile([0.0, 0.0, -1.0], (2, 1))))


class FakeSegmenter(Segmenter):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def segment(self, image: Image, scheme: LabelScheme) -> LabelMask:
        EVENTS.append("segment")
        return LabelMask(np.ones((8, 8), np.int64), scheme)


class FakeRegistrar(Registrar):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def register(self, anatomy: Anatomy, target: LabelledPointCloud[Mi]) -> RegistrationResult:
        EVENTS.append(f"register {target.counts()['shell']}")
        return RegistrationResult(Transform.identity(Pri, Mi), 1.0, 0.0, np.zeros((0, 2)), 0.0)


class FakeDetector(ToolTipDetector):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def detect(self, image: Image) -> ToolTipDetection | None:
        return None


class FakeCalibrator(Calibrator):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def calibrate(
        self,
        rig: Rig,
        detector: ToolTipDetector,
        stereo: StereoCalibration,
        surface: SurfaceMap[Mi],
    ) -> CalibrationResult:
        EVENTS.append("calibrate")
        return CalibrationResult(Transform.identity(Mi, R), np.zeros(3), 0.0)


class FakeTrajectory(TrajectoryOptimiser):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def plan(
        self,
        constraint: TaskConstraint,
        prior_to_mi: Transform[Pri, Mi],
        surface: SurfaceMap[Mi],
        mi_to_r: Transform[Mi, R],
    ) -> MillingPlan:
        EVENTS.append("plan")
        path = constraint.contour.transformed(mi_to_r @ prior_to_mi)
        return MillingPlan(path, path, constraint.thickness, path.points, np.arange(len(path)))


class FakePerceiver(BoundaryPerceiver):
    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def estimate(
        self, probes: Sequence[ProbeResponse], milling: Sequence[MillingSample]
    ) -> BoundaryEstimate:
        return BoundaryEstimate(np.ones(1), 1.0, 0.0, np.zeros(1))


@dataclass(frozen=True)
class StepsConfig:
    """How the scripted controller behaves: steps before S_term, or a fault at a step."""

    steps: int = 2
    fault_at: int = -1


class ScriptedController(MillingController):
    def __init__(self, config: StepsConfig) -> None:
        self.config = config

    def start(self, plan: MillingPlan) -> ControlContext:
        return ControlContext(plan)

    def step(
        self, context: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, recorder: Recorder
    ) -> None:
        if context.k == self.config.fault_at:
            raise RuntimeError("F/T stream gap")
        rig.spindle.set_running(True)
        rig.arm.follow(context.plan.tau_open, 1.0)
        recorder.scalar("controller/u_k", 0.5)
        context.k += 1
        if context.k >= self.config.steps:
            context.enter(MillingState.TERM)


class ListRecorder(Recorder):
    """Keeps every call, so a test can see what each stage reported."""

    log: ClassVar[list[tuple[str, str]]] = []

    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def set_time(self, step: int, sim_s: float) -> None:
        pass

    def properties(self, values: Mapping[str, str | int | float | bool]) -> None:
        ListRecorder.log.append(("properties", ",".join(sorted(values))))

    def classes(self, scheme: LabelScheme) -> None:
        ListRecorder.log.append(("classes", ",".join(scheme.names)))

    def frame(self, entity: str, transform: Transform[Any, Any]) -> None:
        ListRecorder.log.append(("frame", entity))

    def poses(self, entity: str, track: PoseTrack[Any, Any]) -> None:
        ListRecorder.log.append(("poses", entity))

    def scalar(self, entity: str, value: float) -> None:
        ListRecorder.log.append(("scalar", entity))

    def series(
        self, entity: str, time_s: FloatArray, values: FloatArray, names: Sequence[str]
    ) -> None:
        ListRecorder.log.append(("series", entity))

    def points(
        self,
        entity: str,
        points: Points[Any],
        labels: Sequence[int] | None = None,
        values: Sequence[float] | None = None,
    ) -> None:
        ListRecorder.log.append(("points", entity))

    def path(self, entity: str, points: Points[Any]) -> None:
        ListRecorder.log.append(("path", entity))

    def mesh(
        self,
        entity: str,
        mesh: TriangleMesh[Any],
        labels: Sequence[int] | None = None,
        rgba: tuple[float, float, float, float] | None = None,
    ) -> None:
        ListRecorder.log.append(("mesh", entity))

    def curve(self, entity: str, x: Sequence[float], y: Sequence[float]) -> None:
        ListRecorder.log.append(("curve", entity))

    def image(self, entity: str, image: Image) -> None:
        ListRecorder.log.append(("image", entity))

    def camera(self, entity: str, intrinsics: CameraIntrinsics, distance_mm: float) -> None:
        ListRecorder.log.append(("camera", entity))

    def segmentation(self, entity: str, mask: LabelMask) -> None:
        ListRecorder.log.append(("segmentation", entity))

    def text(self, entity: str, message: str) -> None:
        ListRecorder.log.append(("text", f"{entity}: {message}"))

    def document(self, entity: str, data: Mapping[str, Any]) -> None:
        ListRecorder.log.append(("document", entity))

    def close(self) -> None:
        ListRecorder.log.append(("close", ""))


class DoublesPlugin:
    """Registers every double under the name ``fake`` (recorder: ``list``)."""

    __name__ = "doubles"

    @hookimpl
    def biomill_components(self) -> list[ComponentSpec[Any, Any]]:
        return [
            ComponentSpec(Backend, "fake", FakeBackend, NoConfig, "Scripted rig."),
            ComponentSpec(PriorSource, "fake", FlatPrior, NoConfig, "A flat 2x2 mm patch."),
            ComponentSpec(Task, "square", SquareTask, SquareConfig, "A square on the patch."),
            ComponentSpec(SurfaceReconstructor, "fake", FakeReconstructor, NoConfig, "Two points."),
            ComponentSpec(Segmenter, "fake", FakeSegmenter, NoConfig, "Everything is shell."),
            ComponentSpec(Registrar, "fake", FakeRegistrar, NoConfig, "Identity."),
            ComponentSpec(ToolTipDetector, "fake", FakeDetector, NoConfig, "Never finds it."),
            ComponentSpec(Calibrator, "fake", FakeCalibrator, NoConfig, "Identity."),
            ComponentSpec(TrajectoryOptimiser, "fake", FakeTrajectory, NoConfig, "The contour."),
            ComponentSpec(BoundaryPerceiver, "fake", FakePerceiver, NoConfig, "Always through."),
            ComponentSpec(MillingController, "fake", ScriptedController, StepsConfig, "Scripted."),
            ComponentSpec(Recorder, "list", ListRecorder, NoConfig, "Keeps calls in a list."),
        ]
