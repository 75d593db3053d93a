"""Recorders: Rerun (.rrd files) and a null recorder."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from annotated_types import Ge, Le
from scipy.spatial.transform import Rotation

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec, NoConfig
from biomill_core.errors import InputError
from biomill_core.geometry import Points, Transform
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import Recorder
from biomill_core.values import (
    CameraIntrinsics,
    Image,
    LabelMask,
    LabelScheme,
    PoseTrack,
    TriangleMesh,
)


class NullRecorder(Recorder):
    """Discards everything: for benchmarks and runs nobody will look at."""

    def __init__(self, config: NoConfig) -> None:
        self.config = config

    def set_time(self, step: int, sim_s: float) -> None:
        pass

    def properties(self, values: Mapping[str, str | int | float | bool]) -> None:
        pass

    def classes(self, scheme: LabelScheme) -> None:
        pass

    def frame(self, entity: str, transform: Transform[Any, Any]) -> None:
        pass

    def poses(self, entity: str, track: PoseTrack[Any, Any]) -> None:
        pass

    def scalar(self, entity: str, value: float) -> None:
        pass

    def series(
        self, entity: str, time_s: FloatArray, values: FloatArray, names: Sequence[str]
    ) -> None:
        pass

    def points(
        self,
        entity: str,
        points: Points[Any],
        labels: Sequence[int] | None = None,
        values: Sequence[float] | None = None,
    ) -> None:
        pass

    def path(self, entity: str, points: Points[Any]) -> None:
        pass

    def mesh(
        self,
        entity: str,
        mesh: TriangleMesh[Any],
        labels: Sequence[int] | None = None,
        rgba: tuple[float, float, float, float] | None = None,
    ) -> None:
        pass

    def curve(self, entity: str, x: Sequence[float], y: Sequence[float]) -> None:
        pass

    def image(self, entity: str, image: Image) -> None:
        pass

    def camera(self, entity: str, intrinsics: CameraIntrinsics, distance_mm: float) -> None:
        pass

    def segmentation(self, entity: str, mask: LabelMask) -> None:
        pass

    def text(self, entity: str, message: str) -> None:
        pass

    def document(self, entity: str, data: Mapping[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class RerunConfig:
    """``path``: the .rrd to write; an existing one is refused unless ``overwrite``.
    ``jpeg_quality``: camera images are stored as JPEG of this quality (1-100).
    ``live``: also stream to a Rerun viewer while the run goes on: the one listening on
    127.0.0.1:``live_port``, spawned there if none is (the file is written either way)."""

    path: str = "biomill.rrd"
    application_id: str = "biomill"
    overwrite: bool = False
    jpeg_quality: Annotated[int, Ge(1), Le(100)] = 90
    live: bool = False
    live_port: Annotated[int, Ge(1), Le(65535)] = 9876


PROPERTIES = "biomill"
"""The recording property (``/__properties/biomill``) that holds the run's description."""

# Class colours by id (0 = background, drawn faint): distinct under red-green colour blindness.
_PALETTE = (
    (80, 80, 80, 60),
    (230, 159, 0, 255),
    (86, 180, 233, 255),
    (0, 158, 115, 255),
    (240, 228, 66, 255),
    (0, 114, 178, 255),
    (213, 94, 0, 255),
    (204, 121, 167, 255),
)


def _value_colours(values: Sequence[float]) -> np.ndarray:
    """Blue (0, intact) through yellow to red (1, through) for values in [0, 1]."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)[:, None]
    lo, mid, hi = np.array([40, 90, 220]), np.array([240, 220, 60]), np.array([220, 40, 40])
    rgb = np.where(v < 0.5, lo + (mid - lo) * (2 * v), mid + (hi - mid) * (2 * v - 1))
    return np.asarray(rgb, dtype=np.uint8)


def _quaternions(matrices: np.ndarray) -> np.ndarray:
    """(n, 4) quaternions x, y, z, w (Rerun's order, and scipy's) of (n, 4, 4) poses."""
    return np.asarray(Rotation.from_matrix(matrices[:, :3, :3]).as_quat(), dtype=np.float32)


def default_blueprint() -> rrb.Blueprint:
    """What a person sees on opening a recording: the scene in {R} and a close-up of the
    workpiece beside the stereo pair, the time series (wrench, U_k, Gamma), the probe curves
    and the state log. (Entity filters take ``/**`` only at the end: no ``probe_*``.)"""
    workpiece = [  # the specimen's scale: the arm, the stand, the cameras would frame a metre
        "+ /r/mi/**",
        "- /r/mi/left/**",
        "- /r/mi/right/**",
        "+ /r/plan/**",
        "+ /r/executed/**",
        "+ /r/perception/**",
        "+ /truth/specimen/**",
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(
                    # the truth (simulation) beside the estimates: /r is {R} at the root
                    rrb.Spatial3DView(
                        origin="/r", contents=["/r/**", "/truth/**"], name="Scene {R}"
                    ),
                    rrb.Spatial3DView(origin="/r", contents=workpiece, name="Workpiece {R}"),
                ),
                rrb.TextLogView(
                    origin="/", contents=["/controller/state", "/run/**"], name="State log"
                ),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="/r/mi/left", name="Left camera"),
                    rrb.Spatial2DView(origin="/r/mi/right", name="Right camera"),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="/rig/force_n", name="F/T force (N, {Tool})"),
                    rrb.TimeSeriesView(origin="/rig/torque_nmm", name="F/T torque (N mm)"),
                    rrb.TimeSeriesView(
                        origin="/controller",
                        contents=[
                            "/controller/U_k",
                            "/controller/sigma_g",
                            "/controller/sigma_d",
                            "/controller/sigma_b",
                        ],
                        name="U_k and its parts",
                    ),
                    rrb.TimeSeriesView(
                        origin="/perception", contents=["/perception/gamma_trans"], name="Gamma"
                    ),
                    rrb.TimeSeriesView(origin="/rig/spindle", name="Spindle"),
                ),
                rrb.Tabs(
                    rrb.Spatial2DView(
                        origin="/perception",
                        contents=[
                            "+ /perception/**",  # every probe_i's curve
                            "- /perception/gamma_i",
                            "- /perception/surface_offset_mm",
                            "- /perception/gamma_trans",
                        ],
                        name="Probe force (N) vs displacement (mm)",
                    ),
                    rrb.TextDocumentView(origin="/run/outcome", name="Outcome"),
                ),
                row_shares=[2, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim"),
        collapse_panels=False,
    )


class RerunRecorder(Recorder):
    """Writes a Rerun recording; timelines ``step`` (k) and ``sim`` (simulated seconds).

    Geometry lives under ``r`` ({R}): ``r/mi`` is placed by T_{Mi->R} and ``r/mi/pri`` by
    T_{Pri->Mi}, so the prior, the target and the plan share one scene. The run's
    description (task, seed, config, version, outcome) is the recording property
    ``biomill``; a default blueprint goes with every file.
    The stream goes to ``.NAME.partial`` beside ``path`` and is renamed onto ``path`` by
    ``close``, so an existing recording is replaced only by a finished one; a killed run
    leaves its partial file, readable up to its last flush. ``path.lock`` (the writer's pid)
    keeps a second live run off the same path.
    """

    def __init__(self, config: RerunConfig) -> None:
        self.config = config
        path = Path(config.path)
        if not path.parent.exists():
            raise InputError(f"recording directory {str(path.parent)!r} does not exist")
        if path.exists() and not config.overwrite:
            raise InputError(
                f"recording {str(path)!r} exists; choose another path, or pass --overwrite "
                "(recorder.overwrite=true)"
            )
        self._path = path
        self._lock = _take_lock(path.with_name(path.name + ".lock"))
        self._partial = path.with_name(f".{path.name}.partial")
        self._named: set[str] = set()
        self._stream = rr.RecordingStream(config.application_id)
        try:
            if config.live:
                _spawn_viewer(config.live_port)
                self._stream.set_sinks(
                    rr.FileSink(str(self._partial)),
                    rr.GrpcSink(f"rerun+http://127.0.0.1:{config.live_port}/proxy"),
                    default_blueprint=default_blueprint(),
                )
            else:
                self._stream.save(str(self._partial), default_blueprint=default_blueprint())
        except Exception as exc:  # rerun raises its own types for an unwritable file
            self._lock.unlink(missing_ok=True)
            raise InputError(f"cannot write recording {str(path)!r}: {exc}") from None
        self._stream.send_recording_name(path.stem)
        # {R} is z up (the arm stands on its base); the viewer then orbits sensibly
        self._stream.log("r", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def set_time(self, step: int, sim_s: float) -> None:
        self._stream.set_time("step", sequence=step)
        self._stream.set_time("sim", duration=sim_s)

    def properties(self, values: Mapping[str, str | int | float | bool]) -> None:
        self._stream.send_property(PROPERTIES, rr.AnyValues(True, **dict(values)))

    def classes(self, scheme: LabelScheme) -> None:
        info = [
            rr.AnnotationInfo(id=i, label=name, color=_PALETTE[i % len(_PALETTE)])
            for i, name in enumerate(scheme.names)
        ]
        self._stream.log("/", rr.AnnotationContext(info), static=True)

    def frame(self, entity: str, transform: Transform[Any, Any]) -> None:
        m = transform.matrix
        q = _quaternions(m[None])[0]
        self._stream.log(
            entity,
            rr.Transform3D(translation=m[:3, 3], quaternion=rr.Quaternion(xyzw=q)),
            rr.TransformAxes3D(axis_length=2.0),
        )

    def poses(self, entity: str, track: PoseTrack[Any, Any]) -> None:
        if len(track) == 0:
            return
        m = track.matrices
        self._stream.send_columns(
            entity,
            indexes=[rr.TimeColumn("sim", duration=track.time_s)],
            columns=rr.Transform3D.columns(
                translation=m[:, :3, 3].astype(np.float32), quaternion=_quaternions(m)
            ),
        )

    def scalar(self, entity: str, value: float) -> None:
        self._stream.log(entity, rr.Scalars(float(value)))

    def series(
        self, entity: str, time_s: FloatArray, values: FloatArray, names: Sequence[str]
    ) -> None:
        if len(time_s) == 0:
            return
        v = np.asarray(values, dtype=np.float64).reshape(len(time_s), len(names))
        if entity not in self._named:  # the lines' names, once per entity
            self._stream.log(entity, rr.SeriesLines(names=list(names)), static=True)
            self._named.add(entity)
        # one entity, one row per sample holding every channel: one time column and one
        # row id per sample instead of one per channel (a third of the bytes for a wrench)
        self._stream.send_columns(
            entity,
            indexes=[rr.TimeColumn("sim", duration=np.asarray(time_s, dtype=np.float64))],
            columns=rr.Scalars.columns(scalars=v),
        )

    def points(
        self,
        entity: str,
        points: Points[Any],
        labels: Sequence[int] | None = None,
        values: Sequence[float] | None = None,
    ) -> None:
        ids = None if labels is None else np.asarray(labels, dtype=np.uint16)
        colours = None if values is None else _value_colours(values)
        radius = 0.01 if values is None else 0.08  # probe points stand out of the surface
        self._stream.log(
            entity, rr.Points3D(points.xyz, class_ids=ids, colors=colours, radii=radius)
        )

    def path(self, entity: str, points: Points[Any]) -> None:
        self._stream.log(entity, rr.LineStrips3D([points.xyz], radii=0.01))

    def mesh(
        self,
        entity: str,
        mesh: TriangleMesh[Any],
        labels: Sequence[int] | None = None,
        rgba: tuple[float, float, float, float] | None = None,
    ) -> None:
        ids = None if labels is None else np.asarray(labels, dtype=np.uint16)
        factor = None if rgba is None else [round(255 * c) for c in rgba]
        self._stream.log(
            entity,
            rr.Mesh3D(
                vertex_positions=mesh.vertices.xyz.astype(np.float32),
                triangle_indices=mesh.faces.astype(np.uint32),
                vertex_normals=mesh.normals.uvw.astype(np.float32),
                class_ids=ids,
                albedo_factor=factor,
            ),
        )

    def curve(self, entity: str, x: Sequence[float], y: Sequence[float]) -> None:
        strip = np.column_stack([np.asarray(x, float), np.asarray(y, float)])
        self._stream.log(entity, rr.LineStrips2D([strip]))

    def image(self, entity: str, image: Image) -> None:
        # JPEG: the raw 1280x960 pair was 62 % of a demo recording
        self._stream.log(entity, rr.Image(image.pixels).compress(self.config.jpeg_quality))

    def camera(self, entity: str, intrinsics: CameraIntrinsics, distance_mm: float) -> None:
        k = intrinsics.k
        self._stream.log(
            entity,
            rr.Pinhole(
                focal_length=[float(k[0, 0]), float(k[1, 1])],
                principal_point=[float(k[0, 2]), float(k[1, 2])],
                width=intrinsics.width,
                height=intrinsics.height,
                camera_xyz=rr.ViewCoordinates.RDF,  # OpenCV's optical frame, as {Mi}
                image_plane_distance=float(distance_mm),
            ),
        )

    def segmentation(self, entity: str, mask: LabelMask) -> None:
        small = len(mask.scheme) <= 256  # one byte a pixel where the classes allow it
        ids: np.ndarray = mask.labels.astype(np.uint8) if small else mask.labels.astype(np.uint16)
        self._stream.log(entity, rr.SegmentationImage(ids))

    def text(self, entity: str, message: str) -> None:
        self._stream.log(entity, rr.TextLog(message))

    def document(self, entity: str, data: Mapping[str, Any]) -> None:
        text = json.dumps(data, indent=2, default=_json_default)
        self._stream.log(entity, rr.TextDocument(text, media_type="text/plain"))

    def close(self) -> None:
        try:
            self._stream.flush()
        except RuntimeError:
            if not self.config.live:
                raise
            # the live viewer went away or never came: the file is what must not be lost
        self._stream.disconnect()
        try:
            os.replace(self._partial, self._path)
        finally:
            self._lock.unlink(missing_ok=True)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _spawn_viewer(port: int) -> None:
    """A native viewer on ``port`` unless one listens there already (a second live run
    streams into the same viewer). A viewer that cannot start costs the run nothing: the
    stream to it is dropped, the file is still written."""
    import socket

    with socket.socket() as s:
        s.settimeout(0.2)
        if s.connect_ex(("127.0.0.1", port)) == 0:
            return
    from biomill_core.runs import rerun_executable

    rr.spawn(port=port, connect=False, executable_path=rerun_executable())


def _take_lock(lock: Path) -> Path:
    """Create ``lock`` holding this pid; a lock whose process is gone is taken over."""
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid > 0 and _alive(pid):
                raise InputError(
                    f"recording {str(lock.with_suffix(''))!r} is being written by process {pid}"
                    "; choose another path"
                ) from None
            lock.unlink(missing_ok=True)  # stale: its writer is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return lock
    raise InputError(f"cannot take the recording lock {str(lock)!r}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(Recorder, "null", NullRecorder, NoConfig, "Discards everything logged."),
        ComponentSpec(
            Recorder,
            "rerun",
            RerunRecorder,
            RerunConfig,
            "Writes every stage to a Rerun .rrd recording.",
        ),
    ]
