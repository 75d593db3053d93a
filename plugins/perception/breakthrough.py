"""Passive breakthrough detection from the drilling force and torque (Coulson et al. 2008).

Coulson et al. (Clin. Otolaryngol. 33:343, 2008) drill a cochleostomy with a robot that
watches the force and torque at the tool point and stops at breakthrough, before the endosteum;
their group's patent (Brett, Taylor, Proops, Coulson, Griffiths; US 8,463,421) detects it from
the rates of change of force F and torque T (F', F'', T', T''). As the cap of bone under the
drill gives way both transients fall together, where a harder or softer stretch of bone moves
thrust alone, and the drill has not yet met the membrane. Here, per drilling pass (the F/T
samples of one layer while it fed, time-ordered):

    F = -f_z, T = |m_z|  ({Tool}: pressing reads -f_z; m_z the spindle's load), both smoothed
    over ``smooth_samples`` readings (m_z before its magnitude, so that its noise averages
    out), and engaged once F > ``min_engaged_n``;
    fall_k = min(1 - F_k / max(F_0, max_{j<=k} F_j), 1 - T_k / max(T_0, max_{j<=k} T_j))
    Gamma = clip(max_k fall_k / drop_full, 0, 1)   of the latest pass,

(F_0, T_0) the level the previous pass ended its feed with (so a cap that broke between two
passes still shows; zero for a location's first pass).

``drop_full`` (the joint fall that counts as a full breakthrough) is calibrated on cochlea
seeds >= 2000 (docs/method.md). Milled layer by layer elsewhere, each pass over a path point
is judged the same way (the samples of one path point and pass).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from biomill_core.arrays import FloatArray
from biomill_core.component import ComponentSpec
from biomill_core.errors import InputError
from biomill_core.hookspecs import hookimpl
from biomill_core.interfaces import BoundaryPerceiver
from biomill_core.values import BoundaryEstimate, MillingSample, ProbeResponse
from biomill_plugins.perception.stiffness import mean_estimate


@dataclass(frozen=True)
class ForceBreakthroughConfig:
    """``drop_full``: the joint relative fall of thrust and torque that counts as a full
    breakthrough (Gamma 1); ``min_engaged_n``: thrust below which the drill has not engaged;
    ``smooth_samples``: the moving average's length (readings);
    ``sigma_f``: the noise floor of Gamma in sigma_b."""

    drop_full: float = 1.0  # the cochleostomy's calibration (tasks/cochleostomy.py)
    # three sd of one axis's raw F/T noise (1/320 N, docs/sim-world.md); 0.05 N hid a break
    # under a 0.046 N refinement thrust (docs/method.md, cochleostomy, seventeenth round)
    min_engaged_n: float = 0.01
    smooth_samples: int = 5
    sigma_f: float = 0.02

    def __post_init__(self) -> None:
        if not 0.0 < self.drop_full <= 1.0:
            raise ValueError(f"drop_full must lie in (0, 1], got {self.drop_full}")
        if self.min_engaged_n <= 0.0 or self.sigma_f < 0.0 or self.smooth_samples < 1:
            raise ValueError("min_engaged_n must be > 0, sigma_f >= 0, smooth_samples >= 1")


def smooth(x: FloatArray, n: int) -> FloatArray:
    """Trailing moving average over ``n`` samples (what a driver has at each reading)."""
    if n <= 1 or len(x) == 0:
        return x
    c = np.cumsum(np.r_[0.0, x])
    k = np.arange(1, len(x) + 1)
    lo = np.maximum(k - n, 0)
    out: FloatArray = (c[k] - c[lo]) / (k - lo)
    return out


class ForceBreakthrough(BoundaryPerceiver):
    """Breakthrough from the joint fall of drilling thrust and torque within a pass."""

    needs_probes: ClassVar[bool] = False

    def __init__(self, config: ForceBreakthroughConfig) -> None:
        self.config = config

    def _smoothed(self, thrust_n: FloatArray, torque_nmm: FloatArray) -> tuple[FloatArray, ...]:
        n = self.config.smooth_samples
        f = smooth(np.asarray(thrust_n, dtype=np.float64), n)
        t = np.abs(smooth(np.asarray(torque_nmm, dtype=np.float64), n))  # signed noise averages
        return f, t

    def fall(
        self,
        thrust_n: FloatArray,
        torque_nmm: FloatArray,
        before: tuple[float, float] = (0.0, 0.0),
    ) -> float:
        """The largest joint relative fall of one pass's thrust and torque below their
        running peaks (0: none); ``before``: the (thrust, torque) the previous pass ended
        its feed with, which the peaks start from (a cap that broke between the passes
        leaves nothing to engage)."""
        c = self.config
        f, t = self._smoothed(thrust_n, torque_nmm)
        if before[0] <= c.min_engaged_n:
            engaged = np.nonzero(f > c.min_engaged_n)[0]
            if engaged.size == 0:
                return 0.0
            f, t = f[engaged[0] :], t[engaged[0] :]
        pf = np.maximum.accumulate(np.maximum(f, before[0]))
        pt = np.maximum.accumulate(np.maximum(t, before[1]))
        fall = np.minimum(1.0 - f / pf, 1.0 - t / np.maximum(pt, 1e-12))
        return float(max(fall.max(), 0.0)) if fall.size else 0.0

    def end_level(self, thrust_n: FloatArray, torque_nmm: FloatArray) -> tuple[float, float]:
        """The smoothed (thrust, torque) at a pass's last reading."""
        f, t = self._smoothed(thrust_n, torque_nmm)
        return (float(f[-1]), float(t[-1])) if f.size else (0.0, 0.0)

    def gamma(
        self,
        thrust_n: FloatArray,
        torque_nmm: FloatArray,
        before: tuple[float, float] = (0.0, 0.0),
    ) -> float:
        fall = self.fall(thrust_n, torque_nmm, before)
        return float(np.clip(fall / self.config.drop_full, 0.0, 1.0))

    def estimate(
        self, probes: Sequence[ProbeResponse], milling: Sequence[MillingSample]
    ) -> BoundaryEstimate:
        if not milling:
            raise InputError("force_breakthrough needs F/T samples taken while milling; got none")
        series: dict[int, dict[int, list[tuple[float, float, float]]]] = defaultdict(
            lambda: defaultdict(list)
        )
        for s in milling:
            w = s.wrench
            series[s.path_index][s.pass_index].append(
                (w.time_s, -float(w.force_n[2]), float(w.torque_nmm[2]))
            )
        idx = np.array(sorted(series), dtype=np.int64)
        g = []
        for i in idx.tolist():
            passes = [np.array(sorted(series[i][k])) for k in sorted(series[i])]
            before = (0.0, 0.0)
            if len(passes) > 1:
                before = self.end_level(passes[-2][:, 1], passes[-2][:, 2])
            g.append(self.gamma(passes[-1][:, 1], passes[-1][:, 2], before))
        return mean_estimate(np.array(g), idx, self.config.sigma_f)


@hookimpl
def biomill_components() -> list[ComponentSpec[Any, Any]]:
    return [
        ComponentSpec(
            BoundaryPerceiver,
            "force_breakthrough",
            ForceBreakthrough,
            ForceBreakthroughConfig,
            "Passive breakthrough: joint fall of drilling thrust and torque (Coulson 2008).",
        )
    ]
