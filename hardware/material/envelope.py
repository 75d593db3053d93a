"""Exact lower envelope of a sphere swept along a straight segment (a capsule), on a grid.

For a cell centre q = (x, y) and a burr centre moving c(t) = p0 + t (p1 - p0), t in [0, 1],
the lowest point of the capsule on the vertical line through q is

    z_env(q) = min_t  c_z(t) - sqrt(r^2 - |q - c_xy(t)|^2)   over the t where |q - c_xy(t)| <= r.

Write |q - c_xy(t)|^2 = C (t - t*)^2 + D with C = |u_xy|^2, t* = (q - c0_xy).u_xy / C and
D the squared perpendicular distance. The function of t is convex (a line minus the square
root of a concave quadratic), so its minimum on the covered interval
[t* - w, t* + w] intersected with [0, 1], w = sqrt((r^2 - D) / C), is its unconstrained
minimiser clipped to that interval. Setting the derivative to zero gives

    t = t* - a sqrt((r^2 - D) / (C^2 + a^2 C)),   a = u_z,

which always lies strictly inside [t* - w, t* + w]. With C = 0 (a vertical or zero move) the
envelope is that of the sphere at the lower end point. No sampling along the segment: the
envelope is exact for any segment length, so a caller may sweep many physics steps at once.
"""

from __future__ import annotations

import numpy as np

from biomill_core.arrays import FloatArray

_EPS_C = 1e-18


def capsule_lower_envelope(
    x: FloatArray, y: FloatArray, p0: FloatArray, p1: FloatArray, radius: float
) -> FloatArray:
    """Lower envelope z (len(y), len(x)) of the capsule p0-p1 of ``radius``; +inf where the
    capsule does not cover the cell centre. ``x``, ``y``: cell-centre axes (mm).

    Written for speed (it runs once per control period over ~2,800 cells): the cross-track
    distance and t* are separable sums of 1-D terms, every 2-D temporary is reused in place,
    and the clip of the minimiser to the covered interval is a clip to [0, 1] (the
    minimiser always lies inside [t* - w, t* + w]); a cell is covered when
    r^2 - |q - c(t)|^2 >= 0 at that clipped t (up to rounding).
    """
    ux = float(p1[0] - p0[0])
    uy = float(p1[1] - p0[1])
    a = float(p1[2] - p0[2])
    z0 = float(p0[2])
    qx = x - float(p0[0])
    qy = y - float(p0[1])
    c = ux * ux + uy * uy
    r2 = radius * radius
    if c <= _EPS_C:
        t0 = 0.0 if a >= 0.0 else 1.0
        a_sq = (qx * qx)[None, :] + (qy * qy)[:, None]
        covered = a_sq <= r2
        room = np.subtract(r2, a_sq, out=a_sq)
        np.maximum(room, 0.0, out=room)
        z: FloatArray = np.sqrt(room, out=room)
        np.subtract(z0 + a * t0, z, out=z)
        out: FloatArray = np.where(covered, z, np.inf)
        return out
    inv_len = 1.0 / float(np.sqrt(c))
    # D = v^2 (v: signed cross-track distance) and t* = (q - c0).u / C, as outer sums
    room = (qy * (ux * inv_len))[:, None] - (qx * (uy * inv_len))[None, :]
    ds = (qy * (uy / c))[:, None] + (qx * (ux / c))[None, :]
    np.multiply(room, room, out=room)
    np.subtract(r2, room, out=room)  # r^2 - D
    t = np.maximum(room, 0.0)
    np.sqrt(t, out=t)  # w sqrt(C)
    t *= -a * inv_len / float(np.sqrt(c + a * a))
    t += ds
    np.clip(t, 0.0, 1.0, out=t)
    np.subtract(t, ds, out=ds)
    np.multiply(ds, ds, out=ds)
    ds *= c
    np.subtract(room, ds, out=room)  # r^2 - |q - c_xy(t)|^2
    # covered: >= 0 up to rounding (1e-12 r^2, i.e. ~1e-12 mm at the rim), so that a rim
    # cell a sphere on the segment reaches is never lost to the different order of sums
    covered = room >= -1e-12 * r2
    np.maximum(room, 0.0, out=room)
    np.sqrt(room, out=room)
    t *= a
    t += z0
    t -= room
    res: FloatArray = np.where(covered, t, np.inf)
    return res


def circular_segment_area(radius: float, depth: FloatArray | float) -> FloatArray:
    """Area of a circle's segment of height ``depth``: the cross-section of a straight groove
    cut by a sphere of ``radius`` at ``depth`` (for analytic tests)."""
    h = np.clip(np.asarray(depth, dtype=np.float64), 0.0, 2 * radius)
    area: FloatArray = radius**2 * np.arccos((radius - h) / radius) - (radius - h) * np.sqrt(
        np.maximum(2 * radius * h - h * h, 0.0)
    )
    return area
