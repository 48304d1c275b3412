"""Anatomical segment labels (ascending aorta, arch, descending aorta) along a centerline."""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float, Shaped

from .centerline import Centerline

__all__ = ["label_segments"]


def label_segments(
    centerline: Centerline,
    stations: Float[ArrayLike, " S"],
    radius_mm: Float[ArrayLike, " S"] | float,
) -> Shaped[np.ndarray, " S"]:

    """Label stations ``"ascending"``, ``"arch"`` or ``"descending"`` from the geometry.

    A station belongs to the arch when the axial plane (constant LPS ``z``) through it cuts
    the aorta in one piece, i.e. the centerline's other limb at that height is closer
    (horizontally) than the sum of the two radii or does not exist below the top; before the
    arch's highest point it is otherwise ascending, after it descending. This is the
    tracker's and the reference's definition (the first axial slice with one aortic contour).

    Args:
        stations: ``(S,)`` mm; radius_mm: ``(S,)`` lumen radii there (e.g. ``d_max / 2``),
            or a scalar.

    Returns:
        ``(S,)`` array of str.
    """
    s = np.asarray(stations, dtype=np.float64).reshape(-1)
    r = np.broadcast_to(np.asarray(radius_mm, dtype=np.float64), s.shape)
    grid, pts = centerline.sample(0.5)
    z = pts[:, 2]
    top = int(np.argmax(z))
    s_top = grid[top]
    rr = np.interp(grid, s, r)
    out = np.empty(s.shape, dtype=object)
    p_s = centerline.points(s)
    for i, (si, pi) in enumerate(zip(s, p_s)):
        other = slice(top, None) if si <= s_top else slice(0, top + 1)
        zz, gg, pp = z[other], grid[other], pts[other]
        sign = np.sign(zz - pi[2])
        cross = np.flatnonzero(sign[:-1] * sign[1:] <= 0)
        if cross.size == 0:
            out[i] = "ascending" if si <= s_top else "descending"
            continue
        # The crossing nearest to the top along the other limb.
        j = cross[0] if si <= s_top else cross[-1]
        w = (pi[2] - zz[j]) / (zz[j + 1] - zz[j]) if zz[j + 1] != zz[j] else 0.0
        q = pp[j] + w * (pp[j + 1] - pp[j])
        rq = np.interp(gg[j] + w * (gg[j + 1] - gg[j]), grid, rr)
        horiz = float(np.linalg.norm((q - pi)[:2]))
        if horiz < r[i] + rq:
            out[i] = "arch"
        else:
            out[i] = "ascending" if si <= s_top else "descending"
    return out
