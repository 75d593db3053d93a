"""One run's fingerprint, to check that a speed change changed nothing else.

    .venv/bin/python scripts/run_fingerprint.py [--task eggshell] [--seed 0] > after.json
    PYTHONPATH=OLD_TREE .venv/bin/python scripts/run_fingerprint.py > before.json

Runs the task's procedure as ``biomill run TASK --seed S --set recorder.name=null`` does
(through ``biomill_core.api``) with every stereo pair the MuJoCo camera delivers hashed, and
prints JSON: the outcome, the evaluation, the simulated time, T_{Mi->R} and its residuals and
the registration's T (every float as ``repr``), SHA-256 digests of the frames, the
controller's states and the plan, then the CPU seconds of each stage and of the run. Two runs
are equivalent when everything but the ``cpu`` entries is equal. OLD_TREE: a copy of the
editable install's package folders (``cp -rL build/__editable__*/ OLD``) with the old files.
docs/performance.md ("The calibration's frames") used it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import resource
import time

import numpy as np

from biomill_core import api
from biomill_core.values import StereoPair
from biomill_hardware.mujoco import backend, microscope  # sets MUJOCO_GL=egl if unset


def _floats(values: np.ndarray) -> list[str]:
    return [repr(float(x)) for x in values]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="eggshell")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    frames: list[str] = []
    capture = backend.MujocoCamera.capture

    def hashed(self: backend.MujocoCamera) -> StereoPair:
        pair = capture(self)
        blob = pair.left.pixels.tobytes() + pair.right.pixels.tobytes()
        frames.append(hashlib.sha256(blob).hexdigest()[:16])
        return pair

    backend.MujocoCamera.capture = hashed  # type: ignore[method-assign]
    cfg = api.configure(args.task, "recorder.name=null", seed=args.seed)
    t0 = time.process_time()
    rep = api.run(cfg)
    cpu = time.process_time() - t0
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cal, reg = rep.calibration, rep.registration
    out = {
        "microscope_module": microscope.__file__,
        "outcome": rep.outcome,
        "evaluation": rep.evaluation,
        "sim_seconds": repr(rep.sim_seconds),
        "refinement_iterations": rep.refinement_iterations,
        "calibration_T": _floats(cal.transform.matrix.ravel()) if cal else None,
        "calibration_residuals_mm": _floats(cal.residuals_mm) if cal else None,
        "registration_T": _floats(reg.transform.matrix.ravel()) if reg else None,
        "frames_sha256": frames,
        "states_sha256": hashlib.sha256(pickle.dumps(rep.states)).hexdigest()[:16],
        "plan_sha256": hashlib.sha256(pickle.dumps(rep.plan)).hexdigest()[:16],
        "cpu": {
            "stages_s": {t.stage: round(t.cpu_s, 2) for t in rep.stage_times},
            "run_s": round(cpu, 2),
            "user_sys_s": [round(usage.ru_utime, 2), round(usage.ru_stime, 2)],
        },
    }
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()
