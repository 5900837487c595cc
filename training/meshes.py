"""Triangle-mesh building blocks shared by the indoor (synth.py) and outdoor (lidar.py) generators.

MeshBuilder collects boxes, cylinders, cones, ellipsoids and heightfields into objects (one
ray-casting geometry id each, with how often the sensor misses them); the rotation helpers
(_rotz, axis_angle, and the samplers random_rotation and uniform_rotation, which training and
the constructed pairs use too) place them; smooth_noise gives the smooth random fields that
bump surfaces and modulate sensor noise.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy import ndimage

_BOX_F = np.array(
    [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ],
    dtype=np.int32,
)  # fmt: skip
_BOX_V = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=np.float64) - 0.5


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def random_rotation(rng: np.random.Generator, max_angle: float = np.pi) -> np.ndarray:
    """Uniform axis, angle uniform in [0, max_angle]."""
    return axis_angle(rng.normal(size=3), rng.uniform(0, max_angle))


def uniform_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform over all rotations: a normalised Gaussian quaternion. (random_rotation with
    max_angle = pi is not: its angle is uniform, not the angle of a uniform rotation.)"""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
        ]
    )


class MeshBuilder:
    """Collects objects (vertices, triangles, how often the sensor misses them)."""

    def __init__(self) -> None:
        self.objects: list[tuple[np.ndarray, np.ndarray, float]] = []
        self._parts: list[tuple[np.ndarray, np.ndarray]] = []

    # parts accumulate until end_object() groups them into one object (one geometry id)
    def box(self, center, size, yaw: float = 0.0, rot: np.ndarray | None = None) -> None:
        r = _rotz(yaw) if rot is None else rot
        v = (_BOX_V * np.asarray(size)) @ r.T + np.asarray(center)
        self._parts.append((v, _BOX_F))

    def cylinder(self, center, radius: float, height: float, res: int = 16, rot=None) -> None:
        m = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=res, split=1)
        v = np.asarray(m.vertices)
        if rot is not None:
            v = v @ np.asarray(rot).T
        self._parts.append((v + np.asarray(center), np.asarray(m.triangles)))

    def cone(self, center, radius: float, height: float, res: int = 16) -> None:
        m = o3d.geometry.TriangleMesh.create_cone(radius, height, resolution=res, split=1)
        v = np.asarray(m.vertices) - [0, 0, height / 2]
        self._parts.append((v + np.asarray(center), np.asarray(m.triangles)))

    def ellipsoid(self, center, radii, rot=None, res: int = 8) -> None:
        m = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=res)
        v = np.asarray(m.vertices) * np.asarray(radii)
        if rot is not None:
            v = v @ np.asarray(rot).T
        self._parts.append((v + np.asarray(center), np.asarray(m.triangles)))

    def heightfield(self, origin, ax_u, ax_v, normal, hfun, nu: int, nv: int) -> None:
        """Grid over origin + s*ax_u + t*ax_v (s, t in [0,1]) displaced by hfun(s,t)*normal."""
        s, t = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
        h = hfun(s, t)
        p = (
            np.asarray(origin)
            + s[..., None] * np.asarray(ax_u)
            + t[..., None] * np.asarray(ax_v)
            + h[..., None] * np.asarray(normal)
        )
        idx = np.arange(nu * nv).reshape(nu, nv)
        a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        self._parts.append((p.reshape(-1, 3), f))

    def end_object(self, absorb: float = 0.0) -> None:
        if not self._parts:
            return
        vs, fs, off = [], [], 0
        for v, f in self._parts:
            vs.append(v)
            fs.append(f + off)
            off += len(v)
        self.objects.append((np.concatenate(vs), np.concatenate(fs), absorb))
        self._parts = []


def smooth_noise(rng: np.random.Generator, shape, scale: float) -> np.ndarray:
    """Gaussian-filtered white noise, unit std (bumps of about `scale` grid cells)."""
    n = ndimage.gaussian_filter(rng.normal(size=shape), scale, mode="wrap")
    return n / (n.std() + 1e-12)
