"""The interfaces a plugin implements. Each is a small abstract class of typed methods.

The data of one procedure flows down this file: prior -> reconstruction -> segmentation ->
registration -> calibration -> trajectory -> controller <-> backend, with a recorder beside.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.component import Component
from biomill_core.context import ControlContext
from biomill_core.frames import Mi, Pri, R, Tool
from biomill_core.geometry import Points, Transform
from biomill_core.values import (
    Anatomy,
    BodyGeometry,
    BoundaryEstimate,
    CalibrationResult,
    CameraIntrinsics,
    Image,
    LabelledPointCloud,
    LabelMask,
    LabelScheme,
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

if TYPE_CHECKING:
    from biomill_core.registry import Registry

# ---------------------------------------------------------------- backend: the physical rig


class Arm(ABC):
    """The manipulator, commanded by the burr centre's position in {R} (mm).

    The tool keeps its orientation; the drill axis is the rig's fixed approach direction.
    """

    @abstractmethod
    def tip(self) -> Points[R]:
        """The burr centre now, as one point."""

    @abstractmethod
    def pose(self) -> Transform[Tool, R]:
        """T_{Tool->R} now: the burr centre and the tool's axes ({Tool} z along the drill
        axis, out of the tool), so a wrench in {Tool} can be expressed in {R}."""

    @abstractmethod
    def follow(
        self,
        path: Points[R],
        speed_mm_s: float,
        max_force_n: float = math.inf,
        stop_when: Callable[[], bool] | None = None,
    ) -> None:
        """Move the burr centre through ``path`` in order at ``speed_mm_s``; blocks until done.

        A guarded move: where the F/T force on the tool first exceeds ``max_force_n`` the arm
        stops there and raises ``HardwareFault``. ``stop_when`` is asked once per control
        period while the arm moves (a watch on the sensors, such as breakthrough in a
        drilling feed); where it first answers True the arm stops there and ``follow``
        returns without a fault."""

    @abstractmethod
    def retract(self) -> None:
        """Move the tool to the rig's park position: clear of the specimen and out of the
        microscope's view."""

    @abstractmethod
    def stream(self, since_s: float) -> TipTrace:
        """The burr centre as the encoders reported it after ``since_s`` (rig time), one
        sample per control period, oldest first, as the robot controller buffers it."""


class ForceTorqueSensor(ABC):
    """The 6-axis F/T sensor between flange and drill."""

    @abstractmethod
    def read(self) -> Wrench:
        """The latest reading; raises ``HardwareFault`` on a gap or a NaN in the stream."""

    @abstractmethod
    def stream(self, since_s: float) -> list[Wrench]:
        """The readings taken after ``since_s`` (rig time), oldest first, as the sensor's
        driver buffers them (one per control period, a lost packet left out); raises
        ``HardwareFault`` on a NaN, on staleness (a gap) and where the driver's buffer no longer
        holds the readings after ``since_s``."""


class StereoCamera(ABC):
    """The microscopic stereo camera system (MSCS)."""

    @abstractmethod
    def capture(self) -> StereoPair:
        """Take one synchronised stereo pair; raises ``HardwareFault`` when no frame comes. A
        driver may refuse a black, doubled or frozen pair too (the simulated rig's does,
        ``biomill_core.sensing.CheckedCamera``); the run loop checks the pair it images."""

    @abstractmethod
    def calibration(self) -> StereoCalibration:
        """The rig's stereo calibration as the lab obtained it (never the true model)."""


class Spindle(ABC):
    """The microdrill's motor."""

    @abstractmethod
    def set_running(self, on: bool) -> None:
        """Start or stop the burr's rotation. A stall the rig senses while it runs is a
        ``HardwareFault`` of the move under way."""

    @property
    @abstractmethod
    def running(self) -> bool:
        """Whether the burr spins."""


class Rig(ABC):
    """A live connection to one specimen on one backend: the run's physical state."""

    @property
    @abstractmethod
    def arm(self) -> Arm: ...

    @property
    @abstractmethod
    def force_torque(self) -> ForceTorqueSensor: ...

    @property
    @abstractmethod
    def camera(self) -> StereoCamera: ...

    @property
    @abstractmethod
    def spindle(self) -> Spindle: ...

    @abstractmethod
    def now_s(self) -> float:
        """The rig's clock (simulated seconds in simulation)."""

    @abstractmethod
    def close(self) -> None:
        """Release the rig. Called once, after the run loop has made it safe."""


class Telemetry(ABC):
    """Implemented by rigs that can say what their drivers buffered, for recordings.

    Reading it must leave the run alone: no motion, no waiting, no random draws (the
    controller's own sensor reads are ``Arm.stream`` and ``ForceTorqueSensor.stream``)."""

    @abstractmethod
    def geometry(self) -> tuple[BodyGeometry, ...]:
        """The rig's bodies as drawn (arm links, drill, stand), each in its own frame."""

    @abstractmethod
    def trace(self, since_s: float, period_s: float) -> RigTrace:
        """The buffered control periods after ``since_s`` (rig time), one every ``period_s``;
        the F/T reading without the simulated sensor noise (drawing it would change the run)."""


class Backend(Component, ABC):
    """A source of rigs: the MuJoCo simulation or the real hardware."""

    @abstractmethod
    def connect(self, specimen: str, seed: int) -> Rig:
        """Prepare ``specimen`` (``egg``, ``mouse`` or ``cochlea``) and connect to it."""


class Evaluator(ABC):
    """Implemented by backends that know the truth (simulations), never given to plugins.

    The run loop calls ``evaluate`` once, after the safe stop and before the rig closes.
    """

    @abstractmethod
    def evaluate(self, rig: Rig, plan: MillingPlan | None) -> dict[str, Any]:
        """The run's outcome: ``outcome`` (success, membrane_damage or incomplete) and the
        figures behind it (removed volume, overcut, bridges, ...), JSON-ready."""

    @abstractmethod
    def record_truth(self, rig: Rig, recorder: Recorder) -> None:
        """Log what only the evaluator knows (under ``truth/``): called beside ``evaluate``
        and whenever the controller stops milling to perceive (what remains of the shell)."""


# ---------------------------------------------------------------- planning and perception


class PriorSource(Component, ABC):
    """Where a generic anatomical prior's A = {S, D, L} comes from."""

    @abstractmethod
    def load(self) -> Anatomy:
        """Build (or read from the cache) the anatomy in {Pri}."""

    def summary(self, anatomy: Anatomy) -> dict[str, Any]:
        """Figures a reader checks against the literature; sources may add their own."""
        d = anatomy.thickness_mm
        counts = np.bincount(anatomy.labels, minlength=len(anatomy.scheme))
        return {
            "prior": anatomy.name,
            "vertices": len(anatomy.surface),
            "faces": int(anatomy.surface.faces.shape[0]),
            "thickness_mm": {
                "median": float(np.median(d)),
                "p5": float(np.percentile(d, 5)),
                "p95": float(np.percentile(d, 95)),
            },
            "labels": {n: int(c) for n, c in zip(anatomy.scheme.names, counts, strict=True)},
            "landmarks": len(anatomy.landmarks.names),
        }


class SurfaceReconstructor(Component, ABC):
    """Stereo images to the surface map X_surf in {Mi}."""

    @abstractmethod
    def reconstruct(self, pair: StereoPair, calibration: StereoCalibration) -> SurfaceMap[Mi]:
        """Reconstruct the exposed structure with normals towards the camera."""


class Segmenter(Component, ABC):
    """Per-pixel semantic classes of the left image, in the prior's label scheme."""

    @abstractmethod
    def segment(self, image: Image, scheme: LabelScheme) -> LabelMask:
        """Classify every pixel; raises ``InputError`` if ``scheme`` is not the one it knows."""


class Registrar(Component, ABC):
    """Prior to target: T_{Pri->Mi}."""

    @abstractmethod
    def register(self, anatomy: Anatomy, target: LabelledPointCloud[Mi]) -> RegistrationResult:
        """Align the prior's surface to the labelled target; raises ``RegistrationFailed``."""


class ToolTipDetector(Component, ABC):
    """The drill tip's pixel in one camera image."""

    @abstractmethod
    def detect(self, image: Image) -> ToolTipDetection | None:
        """The tip's pixel and confidence, or None when it is not found."""


class Calibrator(Component, ABC):
    """Target to robot: T_{Mi->R}. May move the (non-spinning) tool."""

    @abstractmethod
    def calibrate(
        self,
        rig: Rig,
        detector: ToolTipDetector,
        stereo: StereoCalibration,
        surface: SurfaceMap[Mi],
    ) -> CalibrationResult:
        """Estimate T_{Mi->R}; the spindle stays off throughout."""


class TrajectoryOptimiser(Component, ABC):
    """The open-loop plan tau_open in {R} from the task constraint and the two transforms."""

    @abstractmethod
    def plan(
        self,
        constraint: TaskConstraint,
        prior_to_mi: Transform[Pri, Mi],
        surface: SurfaceMap[Mi],
        mi_to_r: Transform[Mi, R],
    ) -> MillingPlan:
        """Transfer, surface-adapt and layer the contour into a milling plan."""


class BoundaryPerceiver(Component, ABC):
    """Local and global boundary status from probing (active) or milling forces (passive).

    ``needs_probes``: False for a passive perceiver; a controller then does not probe and
    passes only the milling samples, and ``path_indices`` of the estimate name the path
    points whose samples it judged."""

    needs_probes: ClassVar[bool] = True

    @abstractmethod
    def estimate(
        self, probes: Sequence[ProbeResponse], milling: Sequence[MillingSample]
    ) -> BoundaryEstimate:
        """Gamma_i per location, Gamma_trans and sigma_b. ``probes``: every response so far,
        oldest first; a location is judged by its latest one (earlier ones may serve as a
        reference)."""


class MillingController(Component, ABC):
    """Drives the rig through a plan; its evolving state is a ``ControlContext``."""

    @abstractmethod
    def start(self, plan: MillingPlan) -> ControlContext:
        """A fresh context for ``plan``, in the controller's initial state."""

    @abstractmethod
    def step(
        self, context: ControlContext, rig: Rig, perceiver: BoundaryPerceiver, recorder: Recorder
    ) -> None:
        """Advance one execution step k, updating ``context`` and logging to ``recorder``."""


# ---------------------------------------------------------------- tasks, recorders, experiments


class Task(Component, ABC):
    """A milling task: which specimen and prior, the constraint T = {P, D_P}, and defaults."""

    @property
    @abstractmethod
    def specimen(self) -> str:
        """The specimen a backend prepares for this task: ``egg``, ``mouse`` or ``cochlea``."""

    @abstractmethod
    def default_components(self) -> Mapping[str, str]:
        """Role -> component name, for every role the run needs (including ``prior``)."""

    def component_defaults(self) -> Mapping[str, Mapping[str, Any]]:
        """Role -> parameters calibrated for this task's default component in that role,
        used when the run keeps that component; the config's own values override them."""
        return {}

    @abstractmethod
    def constraint(self, anatomy: Anatomy) -> TaskConstraint:
        """The contour P on S with its thickness profile D_P, placed from the landmarks."""


class Recorder(Component, ABC):
    """Where every stage reports. Entity paths are '/'-separated, e.g. ``r/plan/tau_open``.

    An entity's geometry is in the frame of the nearest entity above it placed by ``frame``
    (the root is {R}): ``r/mi`` placed by T_{Mi->R} holds {Mi}, ``r/mi/pri`` by T_{Pri->Mi}
    holds {Pri}. Times: the execution step k and the rig's clock (``sim``)."""

    @abstractmethod
    def set_time(self, step: int, sim_s: float) -> None:
        """Set the execution step k and the simulated (or rig) time for what follows."""

    @abstractmethod
    def properties(self, values: Mapping[str, str | int | float | bool]) -> None:
        """Properties of the whole recording (task, seed, config, version, outcome), read by
        a catalogue without reading the data; a later value of a name replaces it."""

    @abstractmethod
    def classes(self, scheme: LabelScheme) -> None:
        """The names (and colours) of the class ids that later labels refer to."""

    @abstractmethod
    def frame(self, entity: str, transform: Transform[Any, Any]) -> None:
        """From now on, ``entity`` and everything under it are in ``transform.source``, placed
        in its parent's frame ``transform.target`` by ``transform``."""

    @abstractmethod
    def poses(self, entity: str, track: PoseTrack[Any, Any]) -> None:
        """``frame`` over time on the ``sim`` timeline, in one batch."""

    @abstractmethod
    def scalar(self, entity: str, value: float) -> None: ...

    @abstractmethod
    def series(
        self, entity: str, time_s: FloatArray, values: FloatArray, names: Sequence[str]
    ) -> None:
        """Time series on the ``sim`` timeline in one batch: ``values`` (n, len(names))."""

    @abstractmethod
    def points(
        self,
        entity: str,
        points: Points[Any],
        labels: Sequence[int] | None = None,
        values: Sequence[float] | None = None,
    ) -> None:
        """Points, coloured by class (``labels``) or by a value in [0, 1] (``values``)."""

    @abstractmethod
    def path(self, entity: str, points: Points[Any]) -> None:
        """A polyline through ``points`` in order (a planned or executed tool path)."""

    @abstractmethod
    def mesh(
        self,
        entity: str,
        mesh: TriangleMesh[Any],
        labels: Sequence[int] | None = None,
        rgba: tuple[float, float, float, float] | None = None,
    ) -> None:
        """A triangle mesh, coloured per vertex by class (``labels``) or in one colour."""

    @abstractmethod
    def curve(self, entity: str, x: Sequence[float], y: Sequence[float]) -> None:
        """A 2-D curve such as a probe's force against displacement."""

    @abstractmethod
    def image(self, entity: str, image: Image) -> None: ...

    @abstractmethod
    def camera(self, entity: str, intrinsics: CameraIntrinsics, distance_mm: float) -> None:
        """A pinhole camera at ``entity``'s frame (x right, y down, z forward): images logged
        at or under it are drawn in 3D, ``distance_mm`` in front of it."""

    @abstractmethod
    def segmentation(self, entity: str, mask: LabelMask) -> None:
        """A per-pixel class mask (its classes named by ``classes``)."""

    @abstractmethod
    def text(self, entity: str, message: str) -> None: ...

    @abstractmethod
    def document(self, entity: str, data: Mapping[str, Any]) -> None:
        """A JSON-ready mapping (the outcome), kept as JSON."""

    @abstractmethod
    def close(self) -> None:
        """Flush everything; called once, also after a fault."""


class Experiment(Component, ABC):
    """A named experiment run by ``biomill experiment NAME``; its config is its options."""

    @abstractmethod
    def run(self, registry: Registry) -> Mapping[str, Any]:
        """Run it and return the JSON-ready result (rates as fractions in [0, 1])."""

    @abstractmethod
    def report(self, result: Mapping[str, Any]) -> str:
        """The result as a table for a person."""


KINDS: tuple[type[Component], ...] = (
    Backend,
    PriorSource,
    SurfaceReconstructor,
    Segmenter,
    Registrar,
    ToolTipDetector,
    Calibrator,
    TrajectoryOptimiser,
    BoundaryPerceiver,
    MillingController,
    Task,
    Recorder,
    Experiment,
)

KIND_NAMES: dict[type[Component], str] = {
    Backend: "backend",
    PriorSource: "prior",
    SurfaceReconstructor: "reconstructor",
    Segmenter: "segmenter",
    Registrar: "registrar",
    ToolTipDetector: "detector",
    Calibrator: "calibrator",
    TrajectoryOptimiser: "trajectory",
    BoundaryPerceiver: "perceiver",
    MillingController: "controller",
    Task: "task",
    Recorder: "recorder",
    Experiment: "experiment",
}
