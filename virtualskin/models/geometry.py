"""Link surface geometry: ellipsoids fitted to link meshes or inertias, mesh I/O and ray casting.

Every array here is in the frame of one moving body (the Pinocchio joint frame, called the
*link frame*), in metres, unless a docstring says otherwise. Meshes are read with numpy only
(binary and ASCII STL, OBJ), never through MuJoCo, which would recentre them on their
centroid; the URDF visual's scale and pose and the fused link's pose ``T_link_fused`` are
applied so that vertices are link-frame points.

How a link gets its ellipsoid (``link_geometries``):

- robot config ``geometry = "mesh"``: the ellipsoid is fitted to the union of the visual
  meshes of the body and its fused links by ``fit_ellipsoid`` (method ``"solid"`` by
  default: the inertia-equivalent ellipsoid of the uniform-density mesh solid, then scaled
  about its centre so that its surface runs through the middle of the mesh surface; see
  ``fit_ellipsoid`` for the comparison on G1 that chose it).
- robot config ``geometry = "inertia"`` (the paper's rule): the solid ellipsoid with the
  body's URDF mass and inertia tensor, centred at its centre of mass; no mesh is read and the
  returned geometry says so (``source == "inertia"``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from virtualskin.errors import ModelError
from virtualskin.models.conventions import FloatArray

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel
    from virtualskin.models.urdf import Visual

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

FIT_METHODS = ("solid", "shell", "solid-raw", "shell-raw", "enclosing")
"""Choices of ``fit_ellipsoid``'s ``method`` (see there)."""

MIN_SEMI_AXIS = 0.005
"""Smallest semi-axis [m] an ellipsoid from an inertia tensor gets (degenerate tensors)."""

CLOSED_TOLERANCE = 0.01
"""A mesh counts as closed when its enclosed volume changes by at most this share of itself
as the divergence theorem's reference point moves across the mesh's bounding box."""


# =========================================================================== ellipsoid
def _as_points(points: FloatArray, what: str) -> FloatArray:
    array = np.asarray(points, dtype=float)
    if array.ndim == 0 or array.shape[-1] != 3:
        raise ModelError(f"{what} must have shape (..., 3), got {array.shape}")
    return array


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """A solid ellipsoid in a link frame: ``{p : Σ_i (e_i / semi_axes_i)² ≤ 1}``.

    ``e = R_link_ellipsoidᵀ (p − center)`` are a point's coordinates along the principal axes.

    ``center``: ``(3,)`` centre in the link frame [m].
    ``rotation``: ``(3, 3)`` ``R_link_ellipsoid``; its columns are the principal axes in the
    link frame (a proper rotation, det +1).
    ``semi_axes``: ``(3,)`` semi-axis lengths along those columns [m], all positive.

    Compared by identity (``eq=False``): its fields are arrays.
    """

    center: FloatArray
    rotation: FloatArray
    semi_axes: FloatArray

    def __post_init__(self) -> None:
        center = np.array(self.center, dtype=float).reshape(-1)
        rotation = np.array(self.rotation, dtype=float)
        semi_axes = np.array(self.semi_axes, dtype=float).reshape(-1)
        if center.shape != (3,) or semi_axes.shape != (3,) or rotation.shape != (3, 3):
            raise ModelError(
                "Ellipsoid needs center (3,), rotation (3, 3) and semi_axes (3,); got "
                f"{np.shape(self.center)}, {np.shape(self.rotation)}, {np.shape(self.semi_axes)}"
            )
        if not (np.all(np.isfinite(semi_axes)) and np.all(semi_axes > 0)):
            raise ModelError(f"Ellipsoid semi-axes must be positive and finite, got {semi_axes}")
        if not np.all(np.isfinite(center)):
            raise ModelError(f"Ellipsoid center must be finite, got {center}")
        if (not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
                or np.linalg.det(rotation) < 0):
            raise ModelError("Ellipsoid rotation R_link_ellipsoid must be a proper rotation "
                             f"matrix (orthonormal, det +1), got\n{rotation}")
        for name, value in (("center", center), ("rotation", rotation), ("semi_axes", semi_axes)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ basics
    @property
    def volume(self) -> float:
        """Volume ``4/3 π a b c`` [m³]."""
        return float(4.0 / 3.0 * np.pi * np.prod(self.semi_axes))

    def to_ellipsoid(self, points_link: FloatArray) -> FloatArray:
        """Points ``(..., 3)`` from the link frame into principal-axis coordinates [m]."""
        return (_as_points(points_link, "points_link") - self.center) @ self.rotation

    def to_link(self, points_ellipsoid: FloatArray) -> FloatArray:
        """Points ``(..., 3)`` from principal-axis coordinates into the link frame [m]."""
        return _as_points(points_ellipsoid, "points_ellipsoid") @ self.rotation.T + self.center

    def level(self, points_link: FloatArray) -> FloatArray:
        """The paper's Eq. (10) left-hand side ``Σ (e_i / semi_axes_i)² − 1`` ``(...,)``.

        ``points_link``: ``(..., 3)`` points in the link frame [m]. Dimensionless: negative
        inside, zero on the surface, positive outside.
        """
        ratio = self.to_ellipsoid(points_link) / self.semi_axes
        return np.asarray(np.einsum("...i,...i->...", ratio, ratio) - 1.0)

    def contains(self, points_link: FloatArray) -> BoolArray:
        """Whether each point ``(..., 3)`` (link frame [m]) lies inside or on the surface."""
        return np.asarray(self.level(points_link) <= 0.0)

    # ------------------------------------------------------------------ lines
    def _line_quadratic(self, point_link: FloatArray, direction_link: FloatArray
                        ) -> tuple[FloatArray, FloatArray, FloatArray]:
        q = self.to_ellipsoid(point_link) / self.semi_axes
        u = (_as_points(direction_link, "direction_link") @ self.rotation) / self.semi_axes
        q, u = np.broadcast_arrays(q, u)
        a = np.einsum("...i,...i->...", u, u)
        half_b = np.einsum("...i,...i->...", q, u)
        c = np.einsum("...i,...i->...", q, q) - 1.0
        return a, half_b, c

    def intersect_line(self, point_link: FloatArray, direction_link: FloatArray
                       ) -> tuple[FloatArray, FloatArray]:
        """Where the lines ``point + s · direction`` cross the surface: ``(s1, s2)``, s1 ≤ s2.

        ``point_link``, ``direction_link``: ``(..., 3)`` in the link frame (broadcast against
        each other); ``direction`` need not be unit, ``s`` is in units of it. Returns two
        ``(...,)`` arrays; both NaN where the line misses the ellipsoid or the direction is
        zero; ``s1 == s2`` for a tangent line. Closed form (the quadratic of Eq. (10) along the
        line), solved in the cancellation-free form ``s = c / t``, ``t = −(b' ± √disc)``.
        """
        a, half_b, c = self._line_quadratic(point_link, direction_link)
        disc = half_b * half_b - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            root = np.sqrt(disc)
            t = -(half_b + np.copysign(root, half_b))
            first = t / a
            second = np.where(t != 0.0, c / t, first)
            s1 = np.fmin(first, second)
            s2 = np.fmax(first, second)
        miss = ~(disc >= 0.0) | ~(a > 0.0)
        s1 = np.where(miss, np.nan, s1)
        s2 = np.where(miss, np.nan, s2)
        return np.asarray(s1), np.asarray(s2)

    def closest_approach(self, point_link: FloatArray, direction_link: FloatArray
                         ) -> tuple[FloatArray, FloatArray]:
        """The line parameter where Eq. (10)'s level is smallest along each line, and that level.

        The paper's fallback for a line that misses the ellipsoid ("set the discriminant to
        zero"): ``s* = −b / 2a`` of the quadratic, the midpoint of ``(s1, s2)`` when the line
        meets the ellipsoid. Returns ``(s, level)``, each ``(...,)``; the level is ≤ 0 exactly
        when the line meets the ellipsoid. NaN for a zero direction.
        """
        a, half_b, c = self._line_quadratic(point_link, direction_link)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(a > 0, -half_b / a, np.nan)
            level = c - half_b * half_b / a
        return np.asarray(s), np.asarray(np.where(a > 0, level, np.nan))

    # ------------------------------------------------------------------ distances
    def closest_points(self, points_link: FloatArray) -> FloatArray:
        """The nearest surface point ``(..., 3)`` (link frame [m]) to each point ``(..., 3)``.

        Exact up to float rounding (Eberly's root of the Lagrange condition, found by 100
        bisection steps). One approximation: a point exactly on the plane of the two longer
        axes is moved off it by 1e-12 of the longest semi-axis, which picks one of the two
        equally near surface points of a point on the inner medial disc.
        """
        y = self.to_ellipsoid(points_link)
        shape = y.shape
        y = y.reshape(-1, 3)
        order = np.argsort(self.semi_axes)  # ascending: the shortest semi-axis first
        e = self.semi_axes[order]
        z = np.abs(y[:, order])
        sign = np.where(y[:, order] < 0, -1.0, 1.0)
        z[:, 0] = np.maximum(z[:, 0], 1e-12 * e[2])
        offset = e * e - e[0] * e[0]  # τ + offset_i = t + e_i², τ > 0 on the root's branch
        ez = e * z
        lo = np.zeros(len(z))
        hi = np.maximum(e[2] * np.linalg.norm(z, axis=1), e[0] * e[0])
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            ratio = ez / (mid[:, None] + offset)
            positive = np.einsum("ij,ij->i", ratio, ratio) > 1.0
            lo = np.where(positive, mid, lo)
            hi = np.where(positive, hi, mid)
        tau = 0.5 * (lo + hi)
        x = e * e * z / (tau[:, None] + offset)
        closest = np.empty_like(x)
        closest[:, order] = sign * x
        return self.to_link(closest.reshape(shape))

    def distance_to_surface(self, points_link: FloatArray) -> FloatArray:
        """Signed Euclidean distance ``(...,)`` [m] of points ``(..., 3)`` to the surface.

        Negative inside, positive outside; exact up to float rounding (see
        ``closest_points``), not a level-set approximation.
        """
        points = _as_points(points_link, "points_link")
        gap = np.linalg.norm(points - self.closest_points(points), axis=-1)
        return np.asarray(np.where(self.level(points) < 0.0, -gap, gap))

    # ------------------------------------------------------------------ drawing
    def surface_points(self, n: int) -> FloatArray:
        """``n`` points ``(n, 3)`` on the surface (link frame [m]), a Fibonacci lattice mapped
        from the unit sphere: evenly spread in angle, for plotting."""
        if n < 1:
            raise ModelError(f"surface_points needs n ≥ 1, got {n}")
        index = np.arange(n) + 0.5
        polar = np.arccos(1.0 - 2.0 * index / n)
        azimuth = np.pi * (1.0 + 5.0**0.5) * index
        unit = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                         np.cos(polar)], axis=1)
        return self.to_link(unit * self.semi_axes)

    def tessellate(self, n_lat: int = 16, n_lon: int = 32) -> tuple[FloatArray, IntArray]:
        """A closed, outward-oriented triangle mesh of the surface: vertices (link frame [m])
        and faces, from a latitude–longitude grid of ``n_lat`` bands and ``n_lon`` meridians."""
        unit, faces = uv_sphere(n_lat, n_lon)
        return self.to_link(unit * self.semi_axes), faces


# =========================================================================== mesh I/O
_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])
_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_STL_VERTEX = re.compile(rf"vertex\s+({_FLOAT})\s+({_FLOAT})\s+({_FLOAT})")


def weld_vertices(corners: FloatArray) -> tuple[FloatArray, IntArray]:
    """Merge bit-identical corners ``(3F, 3)`` of a triangle soup into vertices and faces.

    Returns ``vertices (V, 3)`` and ``faces (F, 3)``; triangles whose corners coincide after
    welding (zero area) are dropped. Exact comparison: CAD exports repeat shared corners
    bit-for-bit, and a tolerance would merge genuinely distinct, tiny features.
    """
    corners = np.ascontiguousarray(np.asarray(corners, dtype=float) + 0.0)  # −0.0 → 0.0
    if len(corners) % 3:
        raise ModelError(f"a triangle soup needs 3 corners per triangle, got {len(corners)}")
    keys = corners.view(np.dtype((np.void, corners.dtype.itemsize * 3))).reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.int64)
    return corners[first], drop_degenerate(faces)


def used_vertices(vertices: FloatArray, faces: IntArray) -> FloatArray:
    """The vertices ``(U, 3)`` that some face refers to, in vertex order."""
    mask = np.zeros(len(vertices), dtype=bool)
    mask[np.asarray(faces, dtype=np.int64).reshape(-1)] = True
    return np.asarray(vertices, dtype=float)[mask]


def signed_volume(vertices: FloatArray, faces: IntArray) -> float:
    """Volume [m³] enclosed by a closed mesh (divergence theorem); negative for inward faces."""
    corners = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]
    corners = corners - corners.reshape(-1, 3).mean(axis=0)
    return float(np.einsum("ij,ij->", corners[:, 0],
                           np.cross(corners[:, 1], corners[:, 2])) / 6.0)


def drop_degenerate(faces: IntArray) -> IntArray:
    """Faces ``(F, 3)`` without the triangles that repeat a vertex index."""
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return np.asarray(faces[keep], dtype=np.int64)


def read_stl(path: str | Path) -> tuple[FloatArray, IntArray]:
    """Read a binary or ASCII STL file: welded ``vertices (V, 3)`` in file units, ``faces (F, 3)``.

    Binary is recognised by its size (84 + 50 · n bytes), not by the header, since many CAD
    exporters write binary files whose header begins with "solid"; a binary file whose
    triangle count field is wrong is read by its size.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ModelError(f"cannot read mesh {path}: {err}") from err
    count = int.from_bytes(raw[80:84], "little") if len(raw) >= 84 else -1
    ascii_like = raw.lstrip()[:5].lower() == b"solid" and b"facet" in raw[:1000]
    if count >= 0 and len(raw) != 84 + 50 * count and not ascii_like \
            and len(raw) > 84 and (len(raw) - 84) % 50 == 0:
        count = (len(raw) - 84) // 50  # a binary file with a wrong triangle count
    if count >= 0 and len(raw) == 84 + 50 * count:
        records = np.frombuffer(raw, dtype=_STL_RECORD, count=count, offset=84)
        corners = records["vertices"].reshape(-1, 3).astype(float)
    else:
        if not ascii_like:
            raise ModelError(f"{path} is neither a binary STL (size {len(raw)} bytes does not "
                             "match its triangle count) nor an ASCII STL")
        text = raw.decode("ascii", errors="replace")
        found = _STL_VERTEX.findall(text)
        if not found or len(found) % 3:
            raise ModelError(f"ASCII STL {path}: {len(found)} vertex lines, not 3 per facet")
        corners = np.array(found, dtype=float)
    if not np.all(np.isfinite(corners)):
        raise ModelError(f"STL {path} has non-finite vertex coordinates")
    return weld_vertices(corners)


def write_stl(path: str | Path, vertices: FloatArray, faces: IntArray) -> None:
    """Write a binary STL (float32, facet normals from the winding); for tests and export."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    corners = vertices[faces]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    records = np.zeros(len(faces), dtype=_STL_RECORD)
    records["normal"] = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    records["vertices"] = corners
    header = b"binary STL written by virtualskin".ljust(80, b" ")
    Path(path).write_bytes(header + len(faces).to_bytes(4, "little") + records.tobytes())


def read_obj(path: str | Path) -> tuple[FloatArray, IntArray]:
    """Read the geometry of a Wavefront OBJ file: ``vertices (V, 3)`` in file units, ``faces``.

    Only ``v`` and ``f`` records are used (``f a/b/c ...``, negative indices allowed);
    polygons are split into triangle fans.
    """
    path = Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as err:
        raise ModelError(f"cannot read mesh {path}: {err}") from err
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    for number, line in enumerate(lines, start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                vertices.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                index = [int(p.split("/")[0]) for p in parts[1:]]
                index = [i - 1 if i > 0 else len(vertices) + i for i in index]
                faces.extend([index[0], index[k], index[k + 1]] for k in range(1, len(index) - 1))
        except ValueError as err:
            raise ModelError(f"OBJ {path} line {number}: cannot parse {line!r}") from err
    vertex_array = np.array(vertices, dtype=float).reshape(-1, 3)
    face_array = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if face_array.size and (face_array.min() < 0 or face_array.max() >= len(vertex_array)):
        raise ModelError(f"OBJ {path}: a face refers to a vertex that does not exist")
    return vertex_array, drop_degenerate(face_array)


def read_mesh(path: str | Path) -> tuple[FloatArray, IntArray]:
    """Read an STL or OBJ mesh by its suffix: ``vertices (V, 3)`` in file units, ``faces (F, 3)``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".stl":
        return read_stl(path)
    if suffix == ".obj":
        return read_obj(path)
    raise ModelError(f"mesh {path}: format '{suffix}' cannot be read (readable: .stl, .obj); "
                     "for COLLADA meshes set geometry = \"inertia\" in the robot config")


# =========================================================================== tessellation
def box_mesh(size: FloatArray) -> tuple[FloatArray, IntArray]:
    """A box of full extents ``size (3,)`` [m] centred at the origin: 8 vertices, 12 outward faces."""
    half = 0.5 * np.asarray(size, dtype=float).reshape(3)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    faces = np.array([
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = −, x = +
        [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = −, y = +
        [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # z = −, z = +
    ], dtype=np.int64)
    return corners * half, faces


def cylinder_mesh(radius: float, length: float, segments: int = 32
                  ) -> tuple[FloatArray, IntArray]:
    """A closed prism of ``segments`` sides inscribed in a cylinder about z, centred [m]."""
    angle = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    bottom = np.column_stack([ring, np.full(segments, -0.5 * length)])
    top = np.column_stack([ring, np.full(segments, 0.5 * length)])
    vertices = np.vstack([bottom, top, [[0, 0, -0.5 * length], [0, 0, 0.5 * length]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    sides = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments,
                                                                         i + segments], 1)])
    caps = np.concatenate([np.stack([np.full(segments, 2 * segments), j, i], 1),
                           np.stack([np.full(segments, 2 * segments + 1), i + segments,
                                     j + segments], 1)])
    return vertices, np.concatenate([sides, caps]).astype(np.int64)


def uv_sphere(n_lat: int = 16, n_lon: int = 32) -> tuple[FloatArray, IntArray]:
    """A closed, outward unit-sphere mesh from ``n_lat`` latitude bands and ``n_lon`` meridians."""
    if n_lat < 2 or n_lon < 3:
        raise ModelError(f"uv_sphere needs n_lat ≥ 2 and n_lon ≥ 3, got {n_lat}, {n_lon}")
    polar = np.pi * np.arange(1, n_lat) / n_lat
    azimuth = 2.0 * np.pi * np.arange(n_lon) / n_lon
    rings = np.stack([np.outer(np.sin(polar), np.cos(azimuth)),
                      np.outer(np.sin(polar), np.sin(azimuth)),
                      np.outer(np.cos(polar), np.ones(n_lon))], axis=-1).reshape(-1, 3)
    vertices = np.vstack([[[0.0, 0.0, 1.0]], rings, [[0.0, 0.0, -1.0]]])
    south = len(vertices) - 1
    j = np.arange(n_lon)
    k = (j + 1) % n_lon
    faces = [np.stack([np.zeros(n_lon, np.int64), 1 + j, 1 + k], 1)]
    for band in range(n_lat - 2):
        upper, lower = 1 + band * n_lon, 1 + (band + 1) * n_lon
        faces.append(np.stack([upper + j, lower + j, lower + k], 1))
        faces.append(np.stack([upper + j, lower + k, upper + k], 1))
    last = 1 + (n_lat - 2) * n_lon
    faces.append(np.stack([np.full(n_lon, south), last + k, last + j], 1))
    return vertices, np.concatenate(faces).astype(np.int64)


def visual_mesh(visual: Visual, T_link_parent: FloatArray | None = None,
                cache: dict[Path, tuple[FloatArray, IntArray]] | None = None
                ) -> tuple[FloatArray, IntArray]:
    """A URDF visual as a triangle mesh: ``vertices (V, 3)`` [m] in the body frame, ``faces``.

    ``visual``: placed in its URDF link (the *parent* here) by ``xyz_link``/``R_link_visual``;
    mesh files are scaled by ``visual.scale``; boxes, cylinders (32 sides) and spheres
    (16 × 32 grid) are tessellated. ``T_link_parent``: ``(4, 4)`` pose of that URDF link in
    the body frame (a ``Link.T_link_fused`` entry; identity when None). A mirroring scale
    (negative determinant) has its winding reversed, so faces stay outward.
    ``cache``: optional dict of already-read files (path → file-unit mesh).
    """
    if visual.kind == "mesh":
        if visual.mesh is None:
            raise ModelError("a mesh visual without a filename")
        if cache is not None and visual.mesh in cache:
            vertices, faces = cache[visual.mesh]
        else:
            vertices, faces = read_mesh(visual.mesh)
            if cache is not None:
                cache[visual.mesh] = (vertices, faces)
        scale = np.ones(3) if visual.scale is None else np.asarray(visual.scale, float)
        vertices = vertices * scale
        if np.prod(scale) < 0:
            faces = faces[:, ::-1]
    elif visual.kind in ("box", "cylinder", "sphere"):
        size = np.asarray(visual.size, dtype=float).reshape(-1)
        if visual.kind == "box":
            vertices, faces = box_mesh(size)
        elif visual.kind == "cylinder":
            vertices, faces = cylinder_mesh(float(size[0]), float(size[1]))
        else:
            unit, faces = uv_sphere()
            vertices = unit * float(size[0])
    else:
        raise ModelError(f"visual kind '{visual.kind}' is unknown; kinds: mesh, box, cylinder, "
                         "sphere")
    vertices = vertices @ np.asarray(visual.R_link_visual, float).T + visual.xyz_link
    if T_link_parent is not None:
        T = np.asarray(T_link_parent, dtype=float)
        vertices = vertices @ T[:3, :3].T + T[:3, 3]
    return vertices, np.ascontiguousarray(faces, dtype=np.int64)


def merge_meshes(meshes: Iterable[tuple[FloatArray, IntArray]]) -> tuple[FloatArray, IntArray]:
    """Concatenate meshes into one (faces re-indexed); overlaps are kept, not unioned."""
    vertex_list: list[FloatArray] = []
    face_list: list[IntArray] = []
    offset = 0
    for vertices, faces in meshes:
        vertex_list.append(np.asarray(vertices, dtype=float))
        face_list.append(np.asarray(faces, dtype=np.int64) + offset)
        offset += len(vertices)
    if not vertex_list:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.vstack(vertex_list), np.vstack(face_list)


# =========================================================================== mass properties
@dataclass(frozen=True, eq=False)
class MeshMoments:
    """Volume and surface moments of a triangle mesh (link frame).

    ``volume``: enclosed volume by the divergence theorem [m³] (signed: positive for outward
    faces; meaningful only when ``closed``). ``volume_centroid`` ``(3,)`` [m] and
    ``volume_covariance`` ``(3, 3)`` [m²]: the solid's centroid and second central moment per
    unit volume (exact polyhedral integrals). ``area`` [m²], ``area_centroid``,
    ``area_covariance``: the same for the surface, per unit area. ``closed``: whether the volume
    is trustworthy (see ``CLOSED_TOLERANCE``); ``volume_uncertainty`` [m³]: how much the
    volume moves with the reference point (zero for a closed surface).
    """

    volume: float
    volume_centroid: FloatArray
    volume_covariance: FloatArray
    area: float
    area_centroid: FloatArray
    area_covariance: FloatArray
    closed: bool
    volume_uncertainty: float


def mesh_moments(vertices: FloatArray, faces: IntArray) -> MeshMoments:
    """Exact volume and surface moments of a triangle mesh ``vertices (V, 3)``, ``faces (F, 3)``.

    Solid: signed tetrahedra from a reference point o to each face (Tonon 2004):
    ``∫ x xᵀ dV = det/120 (Σ_k v_k v_kᵀ + s sᵀ)`` with ``v_k`` the face corners relative to o
    and ``s = Σ_k v_k``. Surface: ``∫ x xᵀ dA = A/12 (Σ_k v_k v_kᵀ + s sᵀ)`` per triangle.
    An open mesh's volume depends on o by ``(o' − o) · S / 3`` with ``S`` the vector area
    ``½ Σ (b − a) × (c − a)``; ``volume_uncertainty`` is that bound over the bounding box.
    """
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        raise ModelError("mesh_moments needs at least one triangle")
    used = used_vertices(vertices, faces)
    origin = used.mean(axis=0)
    a, b, c = (vertices[faces[:, k]] - origin for k in range(3))
    cross = np.cross(b - a, c - a)
    area_each = 0.5 * np.linalg.norm(cross, axis=1)
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    s = a + b + c

    def weighted_outer(weight: FloatArray) -> FloatArray:
        return np.asarray(sum((corner.T * weight) @ corner for corner in (a, b, c, s)))

    volume = float(det.sum() / 6.0)
    area = float(area_each.sum())
    first_volume = det @ s / 24.0
    second_volume = weighted_outer(det) / 120.0
    first_area = area_each @ s / 3.0
    second_area = weighted_outer(area_each) / 12.0

    vector_area = 0.5 * cross.sum(axis=0)
    diagonal = float(np.linalg.norm(np.ptp(used, axis=0)))
    uncertainty = float(np.linalg.norm(vector_area) * diagonal / 3.0)
    closed = bool(abs(volume) > 0 and uncertainty <= CLOSED_TOLERANCE * abs(volume))

    def central(total: float, first: FloatArray, second: FloatArray
                ) -> tuple[FloatArray, FloatArray]:
        if total == 0:
            return origin.copy(), np.full((3, 3), np.nan)
        mean = first / total
        cov = second / total - np.outer(mean, mean)
        return mean + origin, 0.5 * (cov + cov.T)

    volume_centroid, volume_covariance = central(volume, first_volume, second_volume)
    area_centroid, area_covariance = central(area, first_area, second_area)
    return MeshMoments(volume, volume_centroid, volume_covariance, area, area_centroid,
                       area_covariance, closed, uncertainty)


# =========================================================================== fitting
def _principal(covariance: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Eigenvalues (descending) and a proper rotation with canonical column signs."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    values, vectors = values[::-1], vectors[:, ::-1]
    for k in range(2):
        if vectors[np.argmax(np.abs(vectors[:, k])), k] < 0:
            vectors[:, k] = -vectors[:, k]
    vectors[:, 2] = np.cross(vectors[:, 0], vectors[:, 1])
    return values, vectors


def ellipsoid_from_covariance(center: FloatArray, covariance: FloatArray, factor: float,
                              min_semi_axis: float = 1e-4) -> Ellipsoid:
    """The ellipsoid with semi-axes ``√(factor · λ_i)`` along the covariance's eigenvectors.

    ``factor`` 5: a solid ellipsoid's per-volume covariance is ``diag(a², b², c²) / 5``;
    ``factor`` 3: a thin spherical shell's per-area covariance is ``r² / 3`` (for a
    non-spherical shell this inverse is approximate). Semi-axes below ``min_semi_axis`` [m]
    (flat or degenerate point sets) are raised to it.
    """
    values, rotation = _principal(np.asarray(covariance, dtype=float))
    semi_axes = np.sqrt(np.maximum(factor * values, min_semi_axis**2))
    return Ellipsoid(np.asarray(center, dtype=float), rotation, semi_axes)


def enclosing_ellipsoid(points: FloatArray, tolerance: float = 1e-4,
                        max_iterations: int = 5000) -> Ellipsoid:
    """The minimum-volume ellipsoid enclosing ``points (N, 3)`` [m] (Khachiyan's algorithm).

    Run on the points extreme along 400 spread directions (all convex-hull vertices of a
    typical mesh), then scaled up uniformly so that every input point is inside (coverage 1).
    ``tolerance``: stop when the largest weight update is below it.
    """
    points = _as_points(points, "points").reshape(-1, 3)
    if len(points) < 4:
        raise ModelError(f"enclosing_ellipsoid needs at least 4 points, got {len(points)}")
    directions = Ellipsoid(np.zeros(3), np.eye(3), np.ones(3)).surface_points(400)
    projection = points @ directions.T
    extreme = np.unique(np.concatenate([projection.argmax(0), projection.argmin(0)]))
    hull = points[extreme]
    lifted = np.column_stack([hull, np.ones(len(hull))]).T  # (4, n)
    weights = np.full(len(hull), 1.0 / len(hull))
    for _ in range(max_iterations):
        X = (lifted * weights) @ lifted.T
        try:
            M = np.einsum("ij,ij->j", lifted, np.linalg.solve(X, lifted))
        except np.linalg.LinAlgError as err:
            raise ModelError("enclosing_ellipsoid: the points are coplanar") from err
        j = int(np.argmax(M))
        step = (M[j] - 4.0) / (4.0 * (M[j] - 1.0))
        weights *= 1.0 - step
        weights[j] += step
        if step < tolerance:
            break
    center = hull.T @ weights
    scatter = (hull - center).T @ ((hull - center) * weights[:, None])
    # The ellipsoid is {x : (x − c)ᵀ (3 · scatter)⁻¹ (x − c) ≤ 1}.
    values, rotation = _principal(np.asarray(3.0 * scatter, dtype=float))
    ellipsoid = Ellipsoid(center, rotation, np.sqrt(values))
    worst = float(np.max(ellipsoid.level(points)))
    return scaled(ellipsoid, np.sqrt(1.0 + max(worst, 0.0)))


def scaled(ellipsoid: Ellipsoid, factor: float) -> Ellipsoid:
    """The ellipsoid with every semi-axis multiplied by ``factor``, same centre and axes."""
    return Ellipsoid(ellipsoid.center, ellipsoid.rotation, ellipsoid.semi_axes * factor)


def surface_samples(vertices: FloatArray, faces: IntArray, per_triangle: int = 4
                    ) -> tuple[FloatArray, FloatArray]:
    """Points spread over a mesh surface with their area weights: ``(M, 3)`` [m], ``(M,)`` [m²].

    ``per_triangle`` 4: each triangle gives its centroid and the three points halfway from the
    centroid to its corners, each weighted by a quarter of the triangle's area, so that a large
    facet weighs as much as its area however coarsely it is tessellated; 1: centroids only.
    """
    corners = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]
    centroid = corners.mean(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                         corners[:, 2] - corners[:, 0]), axis=1)
    if per_triangle == 1:
        return centroid, area
    if per_triangle != 4:
        raise ModelError(f"surface_samples: per_triangle must be 1 or 4, got {per_triangle}")
    inner = 0.5 * (corners + centroid[:, None, :])
    points = np.concatenate([centroid[:, None, :], inner], axis=1).reshape(-1, 3)
    return points, np.repeat(area / 4.0, 4)


def fit_scale_to_surface(ellipsoid: Ellipsoid, points: FloatArray,
                         weights: FloatArray | None = None) -> Ellipsoid:
    """Scale an ellipsoid about its centre so that its surface runs through the points' middle.

    The scale ``k`` minimises the weighted mean of ``|r − k ρ|`` over ``points (M, 3)`` [m],
    with ``r`` a point's distance from the centre and ``ρ = r / √(level + 1)`` the
    ellipsoid's radius in that direction (the radial gap, linear in ``k``): a weighted median
    of ``r / ρ``, weighted by ``w ρ``. ``weights``: ``(M,)`` (area), uniform when None.
    """
    points = _as_points(points, "points").reshape(-1, 3)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=float)
    radius = np.linalg.norm(points - ellipsoid.center, axis=1)
    norm = np.sqrt(ellipsoid.level(points) + 1.0)  # = r / ρ
    keep = radius > 0
    ratio = norm[keep]
    weight = (w * np.divide(radius, norm, out=np.zeros_like(radius), where=norm > 0))[keep]
    order = np.argsort(ratio)
    cumulative = np.cumsum(weight[order])
    k = float(ratio[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])
    return scaled(ellipsoid, k)


def fit_ellipsoid(vertices: FloatArray, faces: IntArray, method: str = "solid",
                  moments: MeshMoments | None = None) -> tuple[Ellipsoid, str]:
    """An ellipsoid whose surface approximates a link mesh's surface, for contact localization.

    ``vertices (V, 3)`` [m], ``faces (F, 3)``: the link's mesh (the union of its parts).
    ``moments``: the mesh's ``mesh_moments``, if already computed. ``method``:

    - ``"solid"`` (default): centre, principal axes and axis ratios of the inertia-equivalent
      ellipsoid of the uniform-density solid the mesh encloses (same volume-weighted centroid
      and second moments, exact polyhedral integrals, ``a_i = √(5 λ_i)``), then one common
      scale fitted so that the ellipsoid surface runs through the middle of the mesh surface
      (``fit_scale_to_surface``, area-weighted). The scale undoes the inflation that hollow
      CAD shells cause (a thin spherical shell's solid moments give √(5/3) ≈ 1.29 times its
      radius). Needs a closed mesh (``MeshMoments.closed``): an open one falls back to
      ``"shell"``, and the returned name says so.
    - ``"shell"``: the same from the surface's per-area centroid and covariance, read as a
      thin ellipsoidal shell (``a_i = √(3 λ_i)``, exact for a sphere), then the same scale fit.
      Works on open (non-watertight) meshes.
    - ``"solid-raw"`` / ``"shell-raw"``: those moment ellipsoids without the scale fit.
    - ``"enclosing"``: the minimum-volume enclosing ellipsoid of the vertices (Khachiyan).

    Measured on G1's 30 links (means over links, distances of the mesh to the ellipsoid
    surface: per vertex / area-weighted / the reverse, ellipsoid surface to mesh):
    solid 7.5 / 6.7 / 5.1 mm, shell 7.8 / 6.9 / 5.1 mm, solid-raw 6.8 / 7.4 / 6.4 mm,
    shell-raw 7.6 / 6.9 / 5.2 mm, enclosing 9.6 / 12.9 / 12.6 mm. The enclosing ellipsoid
    lies off the surface of every link with protrusions; a free 9-parameter least-squares
    surface fit gained under 10 % on the two-sided distance at ~100 times the cost, and a
    one-sided one runs off along cylinder-like links.
    Returns the ellipsoid and the name of the method actually used.
    """
    if method not in FIT_METHODS:
        raise ModelError(f"fit method '{method}' is unknown; methods: " + ", ".join(FIT_METHODS))
    if method == "enclosing":
        return enclosing_ellipsoid(used_vertices(vertices, faces)), method
    moments = mesh_moments(vertices, faces) if moments is None else moments
    base = method.removesuffix("-raw")
    if base == "solid" and not moments.closed:
        base = "shell"
    if base == "solid":
        ellipsoid = ellipsoid_from_covariance(moments.volume_centroid,
                                              moments.volume_covariance, 5.0)
    else:
        ellipsoid = ellipsoid_from_covariance(moments.area_centroid, moments.area_covariance,
                                              3.0)
    if method.endswith("-raw"):
        return ellipsoid, f"{base}-raw"
    points, weights = surface_samples(vertices, faces)
    used = base if base == method else f"{base} (mesh not closed)"
    return fit_scale_to_surface(ellipsoid, points, weights), used


def ellipsoid_from_inertia(mass: float, com_link: FloatArray, inertia_com: FloatArray,
                           min_semi_axis: float = MIN_SEMI_AXIS) -> Ellipsoid:
    """The paper's rule: the uniform solid ellipsoid with a body's mass and inertia tensor.

    ``mass`` [kg]; ``com_link`` ``(3,)`` centre of mass in the link frame [m] (the centre);
    ``inertia_com`` ``(3, 3)`` rotational inertia about the CoM, link axes [kg·m²].
    In the principal frame ``I_1 = m (b² + c²) / 5`` etc., so
    ``a² = 5 / (2m) · (I_2 + I_3 − I_1)``. A tensor that breaks the triangle inequality
    (``I_1 > I_2 + I_3``, not a physical body, but found in URDFs) gives a² ≤ 0: such a
    semi-axis is clamped to ``min_semi_axis`` [m], as is any shorter one.
    """
    if not mass > 0:
        raise ModelError(f"the inertia rule needs a positive mass, got {mass} kg")
    inertia = np.asarray(inertia_com, dtype=float)
    values, rotation = _principal(inertia)
    values, rotation = values[::-1], rotation[:, ::-1].copy()  # ascending moments
    rotation[:, 2] = np.cross(rotation[:, 0], rotation[:, 1])
    total = values.sum()
    squared = 5.0 / (2.0 * mass) * (total - 2.0 * values)
    semi_axes = np.sqrt(np.maximum(squared, min_semi_axis**2))
    return Ellipsoid(np.asarray(com_link, dtype=float), rotation, semi_axes)


# =========================================================================== ray casting
def intersect_line_mesh(vertices: FloatArray, faces: IntArray, point_link: FloatArray,
                        direction_link: FloatArray, tolerance: float = 1e-9) -> FloatArray:
    """Line parameters ``s`` (sorted) where ``point + s · direction`` crosses a triangle mesh.

    ``vertices (V, 3)`` [m], ``faces (F, 3)``, ``point_link (3,)`` [m], ``direction_link (3,)``
    (any length; ``s`` is in units of it): Möller–Trumbore over every triangle at once, both
    signs of ``s``, both windings (no culling). A line through a shared edge or vertex hits
    several triangles at one point: parameters closer than ``tolerance`` metres along the line
    are reported once. A line lying in a triangle's plane does not hit that triangle.
    """
    vertices = np.asarray(vertices, dtype=float)
    corners = vertices[np.asarray(faces, dtype=np.int64).reshape(-1, 3)]
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    point = np.asarray(point_link, dtype=float).reshape(3)
    direction = np.asarray(direction_link, dtype=float).reshape(3)
    hit, s = _triangle_hits(corners[:, 0], e1, e2, scale, point, direction)
    found = np.sort(s[hit])
    if len(found) > 1:
        gap = np.diff(found) * np.linalg.norm(direction)
        found = found[np.concatenate([[True], gap > tolerance])]
    return np.asarray(found)


def _triangle_hits(v0: FloatArray, e1: FloatArray, e2: FloatArray, scale: FloatArray,
                   point: FloatArray, direction: FloatArray) -> tuple[BoolArray, FloatArray]:
    """Möller–Trumbore for pairs of (triangle, line) broadcast along leading axes."""
    eps = 1e-9
    pvec = np.cross(direction, e2)
    det = np.einsum("...i,...i->...", e1, pvec)
    length = np.linalg.norm(direction, axis=-1)
    ok = np.abs(det) > 1e-13 * scale * length
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(ok, det, 1.0)
        tvec = point - v0
        u = np.einsum("...i,...i->...", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        v = np.einsum("...i,...i->...", direction, qvec) * inv
        s = np.einsum("...i,...i->...", e2, qvec) * inv
    hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1.0 + eps)
    return hit, s


def _median_tree(tri_lo: FloatArray, tri_hi: FloatArray, leaf_size: int
                 ) -> tuple[list[tuple[FloatArray, FloatArray]], IntArray, IntArray]:
    """A balanced bounding-box hierarchy over triangles, built level by level with numpy.

    Level k cuts the triangle order into ``2^k`` contiguous segments ``[j F / 2^k,
    (j + 1) F / 2^k)``; going one level down re-sorts every segment along the widest extent of
    its triangles' box centres, so that its two halves are a median split. Returns the boxes
    of every level as min and max corners ``(3, 2^k)`` each (root first), the triangle order
    ``(F,)`` and the leaf start offsets ``(2^D + 1,)`` into it.
    """
    n = len(tri_lo)
    centres = 0.5 * (tri_lo + tri_hi)
    depth = max(0, int(np.ceil(np.log2(max(n / leaf_size, 1.0)))))
    order = np.arange(n)
    for level in range(depth):
        starts = (np.arange(2**level) * n) >> level
        seg = np.repeat(np.arange(2**level), np.diff(np.append(starts, n)))
        c = centres[order]
        spread = np.maximum.reduceat(c, starts, axis=0) - np.minimum.reduceat(c, starts, axis=0)
        axis = np.argmax(spread, axis=1)[seg]
        order = order[np.lexsort((c[np.arange(n), axis], seg))]
    lo, hi = tri_lo[order], tri_hi[order]
    boxes = []
    for level in range(depth + 1):
        starts = (np.arange(2**level) * n) >> level
        boxes.append((np.ascontiguousarray(np.minimum.reduceat(lo, starts, axis=0).T),
                      np.ascontiguousarray(np.maximum.reduceat(hi, starts, axis=0).T)))
    offsets = np.append((np.arange(2**depth) * n) >> depth, n)
    return boxes, order, offsets


class MeshRaycaster:
    """Fast line–mesh intersection for many lines against one triangle mesh (link frame).

    Built once per mesh: a balanced bounding-volume hierarchy of axis-aligned boxes (median
    splits, leaves of at most ``leaf_size`` triangles, see ``_median_tree``) with each
    triangle's Möller–Trumbore quantities (corner, two edges) precomputed. A batch of lines
    walks the tree one level at a time, vectorized over all (line, node) pairs still alive
    (slab test of the infinite line against the box), and runs Möller–Trumbore only in the
    leaves it reaches. About 25–45 µs per line for G1's torso (42 518 triangles) in batches.
    """

    def __init__(self, vertices: FloatArray, faces: IntArray, leaf_size: int = 4) -> None:
        self.vertices = np.asarray(vertices, dtype=float)
        self.faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if leaf_size < 1:
            raise ModelError(f"MeshRaycaster leaf_size must be ≥ 1, got {leaf_size}")
        corners = self.vertices[self.faces]
        n = len(self.faces)
        # One padding triangle (index n) with zero edges: never hit.
        self._v0 = np.vstack([corners[:, 0], np.zeros((1, 3))])
        self._e1 = np.vstack([corners[:, 1] - corners[:, 0], np.zeros((1, 3))])
        self._e2 = np.vstack([corners[:, 2] - corners[:, 0], np.zeros((1, 3))])
        self._scale = np.linalg.norm(self._e1, axis=1) * np.linalg.norm(self._e2, axis=1)
        self._levels: list[tuple[FloatArray, FloatArray]] = []
        self._leaf_triangles = np.zeros((0, 1), dtype=np.int64)
        if n == 0:
            return
        pad = 1e-9 * max(float(np.ptp(corners.reshape(-1, 3), axis=0).max()), 1e-12)
        self._levels, order, offsets = _median_tree(corners.min(axis=1) - pad,
                                                    corners.max(axis=1) + pad, leaf_size)
        sizes = np.diff(offsets)
        self._leaf_triangles = np.full((len(sizes), int(sizes.max())), n, dtype=np.int64)
        rank = np.arange(n) - np.repeat(offsets[:-1], sizes)
        self._leaf_triangles[np.repeat(np.arange(len(sizes)), sizes), rank] = order

    @property
    def n_triangles(self) -> int:
        return len(self.faces)

    def intersect_line(self, point_link: FloatArray, direction_link: FloatArray,
                       tolerance: float = 1e-9) -> FloatArray:
        """Sorted line parameters ``(K,)`` of one line's crossings (see ``intersect_lines``)."""
        hits = self.intersect_lines(np.reshape(point_link, (1, 3)),
                                    np.reshape(direction_link, (1, 3)), tolerance=tolerance)[0]
        return hits[np.isfinite(hits)]

    def intersect_lines(self, points_link: FloatArray, directions_link: FloatArray,
                        tolerance: float = 1e-9, chunk: int = 2048) -> FloatArray:
        """Crossings of many lines ``points + s · directions`` with the mesh.

        ``points_link``, ``directions_link``: ``(L, 3)`` in the link frame (directions of any
        length; a zero direction gives no hits). Returns ``(L, K)``: each row's line
        parameters sorted ascending, NaN-padded to the largest count K (K = 0 when no line
        hits). Crossings closer than ``tolerance`` metres along a line (a line through a
        shared edge) are reported once.
        """
        points = _as_points(points_link, "points_link").reshape(-1, 3)
        directions = _as_points(directions_link, "directions_link").reshape(-1, 3)
        points, directions = np.broadcast_arrays(points, directions)
        rows: list[FloatArray] = []
        for start in range(0, len(points), chunk):
            part = slice(start, start + chunk)
            rows.append(self._lines(points[part], directions[part], tolerance))
        width = max((r.shape[1] for r in rows), default=0)
        out = np.full((len(points), width), np.nan)
        row = 0
        for r in rows:
            out[row:row + len(r), :r.shape[1]] = r
            row += len(r)
        return out

    def _lines(self, points: FloatArray, directions: FloatArray, tolerance: float) -> FloatArray:
        n_lines = len(points)
        length = np.linalg.norm(directions, axis=1)
        tiny = np.where(directions >= 0, 1e-300, -1e-300)
        inverse = 1.0 / np.where(np.abs(directions) < 1e-300, tiny, directions)
        line = np.flatnonzero(length > 0) if self._levels else np.zeros(0, np.int64)
        node = np.zeros(len(line), dtype=np.int64)
        points_t, inverse_t = np.ascontiguousarray(points.T), np.ascontiguousarray(inverse.T)
        with np.errstate(over="ignore", invalid="ignore"):
            for level, (lower, upper) in enumerate(self._levels):
                if level:  # each surviving node's two children
                    line = np.repeat(line, 2)
                    node = (2 * node[:, None] + np.arange(2)).reshape(-1)
                p, inv = points_t[:, line], inverse_t[:, line]
                t_a = (lower[:, node] - p) * inv
                t_b = (upper[:, node] - p) * inv
                near = np.minimum(t_a, t_b)
                far = np.maximum(t_a, t_b)
                alive = (np.maximum(np.maximum(near[0], near[1]), near[2])
                         <= np.minimum(np.minimum(far[0], far[1]), far[2]))
                line, node = line[alive], node[alive]
        leaf_id = node
        triangles = self._leaf_triangles[leaf_id]  # (P, width)
        hit, s = _triangle_hits(self._v0[triangles], self._e1[triangles], self._e2[triangles],
                                self._scale[triangles], points[line][:, None, :],
                                directions[line][:, None, :])
        pair, _ = np.nonzero(hit)
        hit_line = line[pair]
        hit_s = s[hit]
        if len(hit_s) == 0:
            return np.zeros((n_lines, 0))
        order = np.lexsort((hit_s, hit_line))
        hit_line, hit_s = hit_line[order], hit_s[order]
        duplicate = np.zeros(len(hit_s), dtype=bool)
        duplicate[1:] = ((hit_line[1:] == hit_line[:-1])
                         & (np.diff(hit_s) * length[hit_line[1:]] <= tolerance))
        hit_line, hit_s = hit_line[~duplicate], hit_s[~duplicate]
        counts = np.bincount(hit_line, minlength=n_lines)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        out = np.full((n_lines, int(counts.max())), np.nan)
        out[hit_line, np.arange(len(hit_line)) - first[hit_line]] = hit_s
        return out


# =========================================================================== link geometry
@dataclass(frozen=True, eq=False)
class LinkGeometry:
    """A searched link's surface: its ellipsoid and its mesh, in the link (joint) frame.

    ``link``: the body's URDF link name. ``ellipsoid``: the Eq. (10) ellipsoid.
    ``vertices (V, 3)`` [m], ``faces (F, 3)``: the union of the body's visual meshes for
    ``source == "mesh"``; for ``source == "inertia"`` no mesh was read and these are the
    ellipsoid itself, tessellated. ``fit``: how the ellipsoid was obtained ("shell", "solid",
    "enclosing", ..., or "inertia"). ``coverage``: share of mesh vertices inside the
    ellipsoid. ``mesh_volume`` [m³]: volume enclosed by the mesh (sum over its parts, overlaps
    counted twice), NaN when the mesh is not closed. ``volume_ratio``: ellipsoid volume over
    ``mesh_volume``. All three are NaN for ``source == "inertia"``. Arrays are read-only.
    """

    link: str
    ellipsoid: Ellipsoid
    vertices: FloatArray
    faces: IntArray
    source: str
    coverage: float
    volume_ratio: float
    mesh_volume: float
    fit: str = ""

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices, dtype=float)
        faces = np.asarray(self.faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 \
                or faces.shape[1] != 3:
            raise ModelError(f"LinkGeometry '{self.link}': vertices must be (V, 3) and faces "
                             f"(F, 3), got {vertices.shape} and {faces.shape}")
        if self.source not in ("mesh", "inertia"):
            raise ModelError(f"LinkGeometry '{self.link}': source '{self.source}' is unknown; "
                             "sources: mesh, inertia")
        for name, value in (("vertices", vertices), ("faces", faces)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @cached_property
    def raycaster(self) -> MeshRaycaster:
        """The mesh's ``MeshRaycaster``, built on first use."""
        return MeshRaycaster(self.vertices, self.faces)

    @cached_property
    def surface_distance(self) -> float:
        """Mean |distance| [m] of the mesh vertices to the ellipsoid surface (NaN: no mesh)."""
        if self.source != "mesh":
            return float("nan")
        vertices = used_vertices(self.vertices, self.faces)
        return float(np.mean(np.abs(self.ellipsoid.distance_to_surface(vertices))))

    def intersect_lines(self, points_link: FloatArray, directions_link: FloatArray
                        ) -> FloatArray:
        """Crossings ``(L, K)`` of lines with the mesh (``MeshRaycaster.intersect_lines``).

        For ``source == "inertia"`` the mesh is the tessellated ellipsoid (chord error about
        2 % of a semi-axis): use ``ellipsoid.intersect_line`` there.
        """
        return self.raycaster.intersect_lines(points_link, directions_link)


def link_mesh(robot: RobotModel, link_name: str,
              cache: dict[Path, tuple[FloatArray, IntArray]] | None = None
              ) -> list[tuple[FloatArray, IntArray]]:
    """The visual meshes of a body and its fused links, each in the body's frame [m].

    One ``(vertices, faces)`` per URDF visual; empty when the body has no visual geometry.
    """
    link = robot.link(link_name)
    parts: list[tuple[FloatArray, IntArray]] = []
    for fused_name, T_link_fused in zip(link.fused, link.T_link_fused, strict=True):
        for visual in robot.visuals.get(fused_name, []):
            try:
                parts.append(visual_mesh(visual, T_link_fused, cache))
            except ModelError as err:
                raise ModelError(f"{robot.name}: link '{link_name}' (visual of "
                                 f"'{fused_name}'): {err}") from err
    return parts


def _inertia_geometry(robot: RobotModel, link_name: str) -> LinkGeometry:
    inertia = robot.model.inertias[robot.link(link_name).joint_id]
    if not inertia.mass > 0:
        raise ModelError(f"{robot.name}: link '{link_name}' has no mass, so the inertia rule "
                         "gives it no ellipsoid; drop it from search_links or add it to "
                         "exclude_links")
    ellipsoid = ellipsoid_from_inertia(float(inertia.mass), np.asarray(inertia.lever),
                                       np.asarray(inertia.inertia))
    vertices, faces = ellipsoid.tessellate()
    nan = float("nan")
    return LinkGeometry(link_name, ellipsoid, vertices, faces, "inertia", nan, nan, nan,
                        fit="inertia")


def mesh_geometry(link_name: str, parts: list[tuple[FloatArray, IntArray]],
                  method: str = "solid") -> LinkGeometry:
    """A link's geometry from its visual meshes ``parts`` (body frame), fitted by ``method``.

    Parts whose faces point inward (negative enclosed volume) are turned outward first.
    """
    oriented = []
    for vertices, faces in parts:
        if len(faces) and signed_volume(vertices, faces) < 0:
            faces = faces[:, ::-1]
        oriented.append((vertices, faces))
    vertices, faces = merge_meshes(oriented)
    if len(faces) == 0:
        raise ModelError(f"link '{link_name}': its visual meshes have no triangles")
    moments = mesh_moments(vertices, faces)
    ellipsoid, used = fit_ellipsoid(vertices, faces, method, moments)
    coverage = float(np.mean(ellipsoid.contains(used_vertices(vertices, faces))))
    mesh_volume = moments.volume if moments.closed else float("nan")
    return LinkGeometry(link_name, ellipsoid, vertices, faces, "mesh", coverage,
                        ellipsoid.volume / mesh_volume, mesh_volume, fit=used)


def link_geometries(robot: RobotModel, method: str = "solid") -> dict[str, LinkGeometry]:
    """The ``LinkGeometry`` of every searched link and every other link with a surface.

    Links below a foot F/T sensor are not searched but still drawn, so they get geometry too.

    ``geometry = "mesh"``: fitted to the visual meshes by ``fit_ellipsoid(method)``; a searched
    link without any visual falls back to the inertia rule and says so (``source``
    "inertia"). ``geometry = "inertia"``: the inertia rule for every link, no mesh read.
    """
    cache: dict[Path, tuple[FloatArray, IntArray]] = {}
    out: dict[str, LinkGeometry] = {}
    names = [link.name for link in robot.links
             if link.name in robot.search_links or robot.link_has_surface(link.name)]
    for name in names:
        if robot.config.geometry == "inertia":
            out[name] = _inertia_geometry(robot, name)
            continue
        parts = link_mesh(robot, name, cache)
        if not parts:
            out[name] = _inertia_geometry(robot, name)
            continue
        out[name] = mesh_geometry(name, parts, method)
    return out
