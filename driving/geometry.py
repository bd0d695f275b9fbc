"""Planar geometry for the scorers, vectorised with numpy (SPEC 2).

Everything is in one planar frame (the ego frame of SPEC 0): boxes are (x, y, psi, length, width)
with (x, y) the box centre and psi the heading of its length axis. Functions broadcast over leading
axes so one call tests all 41 ego states against all agents. Corner order is the nuPlan/NAVSIM one:
front-left, rear-left, rear-right, front-right.

This module knows nothing about scenes, samples or metrics; shapely appears only in
`prepared_union` (area tests, where its prepared geometries are faster than anything numpy does).
"""
from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon

_CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # FL, RL, RR, FR


def box_corners(x, y, psi, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, in the order FL, RL, RR, FR; inputs broadcast."""
    x, y, psi, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, psi, length, width)))
    c, s = np.cos(psi)[..., None], np.sin(psi)[..., None]
    dl = 0.5 * length[..., None] * _CORNER_SIGNS[:, 0]
    dw = 0.5 * width[..., None] * _CORNER_SIGNS[:, 1]
    cx = x[..., None] + dl * c - dw * s
    cy = y[..., None] + dl * s + dw * c
    return np.stack([cx, cy], axis=-1)


def obb_overlap(ax, ay, ac, as_, ahl, ahw, bx, by, bc, bs, bhl, bhw) -> np.ndarray:
    """Separating-axis test for pairs of oriented boxes; True where they overlap or touch.

    Box a has centre (ax, ay), heading cosine/sine (ac, as_), half length/width (ahl, ahw); box b
    likewise. A half width of 0 turns a box into a segment. All arguments broadcast.
    """
    dx, dy = bx - ax, by - ay
    cos_d = np.abs(ac * bc + as_ * bs)  # |cos(psi_b - psi_a)|
    sin_d = np.abs(ac * bs - as_ * bc)  # |sin(psi_b - psi_a)|
    sep = np.abs(dx * ac + dy * as_) > ahl + bhl * cos_d + bhw * sin_d  # a's length axis
    sep |= np.abs(-dx * as_ + dy * ac) > ahw + bhl * sin_d + bhw * cos_d  # a's width axis
    sep |= np.abs(dx * bc + dy * bs) > bhl + ahl * cos_d + ahw * sin_d  # b's length axis
    sep |= np.abs(-dx * bs + dy * bc) > bhw + ahl * sin_d + ahw * cos_d  # b's width axis
    return ~sep


def boxes_overlap(box_a, box_b) -> np.ndarray:
    """Overlap of oriented boxes given as arrays (..., 5) = (x, y, psi, length, width); broadcasts."""
    a, b = np.asarray(box_a, dtype=float), np.asarray(box_b, dtype=float)
    return obb_overlap(
        a[..., 0], a[..., 1], np.cos(a[..., 2]), np.sin(a[..., 2]), 0.5 * a[..., 3], 0.5 * a[..., 4],
        b[..., 0], b[..., 1], np.cos(b[..., 2]), np.sin(b[..., 2]), 0.5 * b[..., 3], 0.5 * b[..., 4],
    )


def points_in_polygon(points, polygon) -> np.ndarray:
    """Even-odd (ray casting) test of points (..., 2) against one simple polygon (M, 2) -> bool (...).

    Points exactly on an edge may fall either way; the scorers use `prepared_union` where strict
    interiors matter.
    """
    p = np.asarray(points, dtype=float)
    poly = np.asarray(polygon, dtype=float)
    px, py = p[..., 0, None], p[..., 1, None]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    straddles = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    crossings = straddles & (px < x_cross)
    return (np.count_nonzero(crossings, axis=-1) % 2) == 1


def prepared_union(polygons) -> shapely.Geometry:
    """The union of polygons (each a list of (x, y)), prepared for fast repeated point tests."""
    geom = shapely.union_all([Polygon(p).buffer(0) for p in polygons])
    shapely.prepare(geom)
    return geom


def points_strictly_inside(geom: shapely.Geometry, points) -> np.ndarray:
    """True where points (..., 2) lie in the interior of `geom` (boundary points are outside)."""
    p = np.asarray(points, dtype=float)
    return shapely.contains_xy(geom, p[..., 0], p[..., 1])


class Polyline:
    """A route or centreline: arc length, projection of points, and points at given arc lengths."""

    def __init__(self, points):
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("a polyline needs at least two (x, y) points")
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        keep = lengths > 1e-9  # zero-length segments carry no direction
        if not keep.any():
            raise ValueError("a polyline needs two distinct points")
        self.starts = pts[:-1][keep]
        self.vectors = seg[keep]
        self.lengths = lengths[keep]
        self.cumulative = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self.length = float(self.cumulative[-1])

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Arc length of the nearest point of the polyline to each point (..., 2), and the signed
        lateral offset (positive to the left of the direction of travel)."""
        p = np.asarray(points, dtype=float)
        rel = p[..., None, :] - self.starts  # (..., S, 2)
        t = np.einsum("...sk,sk->...s", rel, self.vectors) / self.lengths**2
        t = np.clip(t, 0.0, 1.0)
        closest = self.starts + t[..., None] * self.vectors
        d2 = np.sum((p[..., None, :] - closest) ** 2, axis=-1)
        j = np.argmin(d2, axis=-1)
        tj = np.take_along_axis(t, j[..., None], axis=-1)[..., 0]
        s = self.cumulative[j] + tj * self.lengths[j]
        rel_j = np.take_along_axis(rel, j[..., None, None].repeat(2, axis=-1), axis=-2)[..., 0, :]
        v = self.vectors[j]
        cross = v[..., 0] * rel_j[..., 1] - v[..., 1] * rel_j[..., 0]
        lateral = np.sign(cross) * np.sqrt(np.take_along_axis(d2, j[..., None], axis=-1)[..., 0])
        return s, lateral

    def interpolate(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 2) and headings (...) at arc lengths s, extrapolating straight past both ends."""
        s = np.asarray(s, dtype=float)
        j = np.clip(np.searchsorted(self.cumulative, s, side="right") - 1, 0, len(self.lengths) - 1)
        local = s - self.cumulative[j]
        direction = self.vectors[j] / self.lengths[j, None]
        points = self.starts[j] + local[..., None] * direction
        return points, np.arctan2(direction[..., 1], direction[..., 0])
