"""Planar views of a 3-D bed, so that the 2-D renderer, the viewer and the analysis of pictures
serve both dimensions.

A frame of a 3-D run (x (N, 3) m, r, T, contacts) becomes a 2-D frame (x (M, 2) m, r (M,), T,
contacts) in the vertical plane x-z:

* ``slice``: the spheres cut by the plane y = y0 (default the middle of the box), each drawn as
  its circle of intersection, radius sqrt(r^2 - (y - y0)^2), coloured by its temperature; the
  contacts (chains, heat flow) between two cut spheres are kept, with their centres projected
  onto the plane.
* ``front`` (or ``back``): an orthographic view of the bed seen from the front wall (y = 0)
  (or from the back wall), every sphere at full radius, ordered far to near so that a painter's
  raster draws the nearer spheres over the farther ones; contacts are dropped (lines through
  the depth would not show where they are).

Planar frames keep the scalar fields and the time attributes; ``box`` becomes (W, H) and the
``walls`` the 2-D ones (left, right, bottom, top). A 2-D frame is returned unchanged.
"""

from __future__ import annotations

import numpy as np

VIEWS = ("slice", "front", "back")


def planar(frame: dict, view: str = "slice", at: float | None = None) -> dict:
    """The 2-D frame of a 3-D frame (see the module docstring).

    Args:
        frame: x (N, 3) m, r (N,) m, T (N,) K, optionally contacts, wall_contacts, box
            (W, D, H) m, walls (6,) m, and any attributes (time, heat_time, stage, ...).
        view: "slice", "front" or "back".
        at: the slice plane y0 (m); default the middle of the box depth.

    Returns: a frame dict with x (M, 2), r (M,), T (M,), ``index`` (M,) the 3-D particle of each
    row, box (W, H) and walls (4,); contacts renumbered to the rows (slice only).

    Raises:
        ValueError: an unknown view, or a slice plane outside the box.
    """
    x = np.asarray(frame["x"])
    if x.shape[1] == 2:
        return frame
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; expected one of {', '.join(VIEWS)}")
    r, T = np.asarray(frame["r"]), np.asarray(frame["T"])
    box = frame.get("box")
    if box is None and frame.get("walls") is not None:
        w = np.asarray(frame["walls"])
        box = (float(w[1]), float(w[3]), float(w[5]))
    if box is None:
        box = tuple(float((x[:, a] + r).max()) for a in range(3))
    W, D, H = (float(v) for v in box)
    out = {k: v for k, v in frame.items()
           if k not in ("x", "r", "T", "v", "omega", "contacts", "wall_contacts", "box", "walls",
                        "index")}
    if view == "slice":
        y0 = 0.5 * D if at is None else float(at)
        if not 0.0 <= y0 <= D:
            raise ValueError(f"slice plane y = {y0:g} m is outside the box depth 0..{D:g} m")
        dy = x[:, 1] - y0
        keep = np.flatnonzero(np.abs(dy) < r)
        rr = np.sqrt(r[keep] ** 2 - dy[keep] ** 2)
        out["view"] = f"slice y = {y0:.4g} m"
    else:
        depth = x[:, 1] if view == "front" else D - x[:, 1]
        keep = np.argsort(-depth, kind="stable")       # far first: the near ones paint over
        rr = r[keep]
        out["view"] = f"{view} (orthographic)"
    out.update(x=np.stack([x[keep, 0], x[keep, 2]], axis=1), r=rr, T=T[keep], index=keep,
               box=(W, H))
    walls = frame.get("walls")
    if walls is not None:
        w = np.asarray(walls)
        out["walls"] = np.array([w[0], w[1], w[4], w[5]])
    c = frame.get("contacts")
    if view == "slice" and c is not None and len(c.get("i", ())):
        row = np.full(len(x), -1)
        row[keep] = np.arange(len(keep))
        i, j = row[np.asarray(c["i"])], row[np.asarray(c["j"])]
        both = (i >= 0) & (j >= 0)
        cc = {}
        for k, v in c.items():
            v = np.asarray(v)
            cc[k] = v[both]
        cc["i"], cc["j"] = i[both], j[both]
        for k in ("ft", "xi"):
            if k in cc and cc[k].ndim == 2:
                cc[k] = np.linalg.norm(cc[k], axis=1)   # magnitudes in a planar picture
        out["contacts"] = cc
    return out
