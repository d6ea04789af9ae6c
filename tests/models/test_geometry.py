"""Link geometry: ellipsoid closed forms against brute force, mesh I/O, mass properties, ray casting."""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.errors import ModelError
from virtualskin.models import geometry as geo
from virtualskin.models.urdf import Visual, rpy_to_matrix


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] = -q[:, 2]
    return q


def _random_ellipsoid(rng: np.random.Generator) -> geo.Ellipsoid:
    return geo.Ellipsoid(rng.normal(scale=0.1, size=3), _random_rotation(rng),
                         rng.uniform(0.02, 0.2, size=3))


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# --------------------------------------------------------------------------- ellipsoid
def test_ellipsoid_rejects_bad_input():
    with pytest.raises(ModelError, match="semi-axes"):
        geo.Ellipsoid(np.zeros(3), np.eye(3), np.array([0.1, 0.0, 0.1]))
    with pytest.raises(ModelError, match="rotation"):
        geo.Ellipsoid(np.zeros(3), np.diag([1.0, 1.0, -1.0]), np.ones(3))
    with pytest.raises(ModelError, match="center"):
        geo.Ellipsoid(np.zeros(2), np.eye(3), np.ones(3))


def test_level_contains_and_volume():
    rng = np.random.default_rng(0)
    ellipsoid = _random_ellipsoid(rng)
    a, b, c = ellipsoid.semi_axes
    assert ellipsoid.volume == pytest.approx(4 / 3 * np.pi * a * b * c)
    axis_points = ellipsoid.center + ellipsoid.rotation.T * ellipsoid.semi_axes[:, None]
    np.testing.assert_allclose(ellipsoid.level(axis_points), 0.0, atol=1e-12)
    assert ellipsoid.level(ellipsoid.center) == pytest.approx(-1.0)
    np.testing.assert_allclose(ellipsoid.level(ellipsoid.surface_points(500)), 0.0, atol=1e-12)
    # Monte Carlo volume from `contains` (a box around the ellipsoid, 200k samples: ~0.5 %).
    half = np.full(3, ellipsoid.semi_axes.max())
    samples = ellipsoid.center + rng.uniform(-half, half, size=(200_000, 3))
    estimate = ellipsoid.contains(samples).mean() * np.prod(2 * half)
    assert estimate == pytest.approx(ellipsoid.volume, rel=0.03)


def test_intersect_line_matches_brute_force_sampling():
    rng = np.random.default_rng(1)
    for _ in range(10):
        ellipsoid = _random_ellipsoid(rng)
        points = ellipsoid.center + rng.normal(scale=0.15, size=(40, 3))
        directions = _unit(rng, 40) * rng.uniform(0.2, 3.0, size=(40, 1))
        s1, s2 = ellipsoid.intersect_line(points, directions)
        s_closest, level_min = ellipsoid.closest_approach(points, directions)
        step = 1e-4  # in units of the direction; every crossing lies within |s| < 4
        s_grid = np.arange(-40000, 40001) * step
        for k in range(len(points)):
            level = ellipsoid.level(points[k] + s_grid[:, None] * directions[k])
            inside = level <= 0
            # The level along the line is a s² + b s + c: the grid misses its minimum by ≤ a step².
            curvature = np.sum((directions[k] @ ellipsoid.rotation / ellipsoid.semi_axes) ** 2)
            assert level_min[k] <= level.min() + 1e-12
            assert level.min() - level_min[k] <= curvature * step**2
            assert s_closest[k] == pytest.approx(s_grid[np.argmin(level)], abs=step)
            if not inside.any():
                assert np.isnan(s1[k]) and np.isnan(s2[k])
                assert level_min[k] > 0
                continue
            crossings = s_grid[np.flatnonzero(np.diff(inside.astype(int)))]
            assert s1[k] <= s2[k]
            assert s1[k] == pytest.approx(crossings[0], abs=2e-4)
            assert s2[k] == pytest.approx(crossings[-1], abs=2e-4)
        hit = np.isfinite(s1)
        for s in (s1, s2):
            on = points[hit] + s[hit, None] * directions[hit]
            np.testing.assert_allclose(ellipsoid.level(on), 0.0, atol=1e-9)


def test_intersect_line_broadcasts_and_handles_zero_direction():
    ellipsoid = geo.Ellipsoid(np.zeros(3), np.eye(3), np.array([0.3, 0.2, 0.1]))
    s1, s2 = ellipsoid.intersect_line(np.zeros((4, 3)), np.eye(3)[0])
    np.testing.assert_allclose(s1, -0.3)
    np.testing.assert_allclose(s2, 0.3)
    s1, s2 = ellipsoid.intersect_line(np.zeros(3), np.zeros(3))
    assert np.isnan(s1) and np.isnan(s2)
    # A line through the surface point (0.3, 0, 0) and far from the center: tangent line.
    s1, s2 = ellipsoid.intersect_line(np.array([0.3, -1.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    assert s1 == pytest.approx(1.0, abs=1e-6) and s2 == pytest.approx(1.0, abs=1e-6)


def test_distance_to_surface_matches_dense_surface_sampling():
    rng = np.random.default_rng(2)
    ellipsoid = geo.Ellipsoid(np.array([0.01, -0.02, 0.03]), _random_rotation(rng),
                              np.array([0.15, 0.08, 0.04]))
    surface = ellipsoid.surface_points(400_000)  # spacing ≈ 0.3 mm
    points = ellipsoid.center + rng.normal(scale=0.1, size=(60, 3))
    points = np.vstack([points, ellipsoid.center + 0.3 * (points - ellipsoid.center)])
    exact = ellipsoid.distance_to_surface(points)
    closest = ellipsoid.closest_points(points)
    np.testing.assert_allclose(ellipsoid.level(closest), 0.0, atol=1e-9)
    for k, p in enumerate(points):
        brute = np.sqrt(np.min(np.sum((surface - p) ** 2, axis=1)))
        assert abs(exact[k]) <= brute + 1e-9  # the exact distance is the smallest
        assert brute - abs(exact[k]) < 5e-4
    np.testing.assert_array_equal(exact < 0, ellipsoid.level(points) < 0)
    sphere = geo.Ellipsoid(np.zeros(3), np.eye(3), np.full(3, 0.1))
    radii = np.linalg.norm(points, axis=1)
    np.testing.assert_allclose(sphere.distance_to_surface(points), radii - 0.1, atol=1e-12)


# --------------------------------------------------------------------------- mesh I/O
def test_binary_stl_round_trip(tmp_path):
    vertices, faces = geo.box_mesh(np.array([0.3, 0.2, 0.1]))
    vertices = vertices + np.array([0.125, -0.25, 0.5])  # exact in float32
    path = tmp_path / "box.stl"
    geo.write_stl(path, vertices, faces)
    assert path.stat().st_size == 84 + 50 * len(faces)
    read_vertices, read_faces = geo.read_stl(path)
    assert read_vertices.shape == (8, 3) and read_faces.shape == (12, 3)  # welded
    np.testing.assert_allclose(read_vertices[read_faces], vertices[faces].astype(np.float32))


def test_binary_stl_whose_header_says_solid(tmp_path):
    vertices, faces = geo.box_mesh(np.ones(3))
    plain = tmp_path / "plain.stl"
    geo.write_stl(plain, vertices, faces)
    tricky = tmp_path / "tricky.stl"
    tricky.write_bytes(b"solid exported by a CAD tool".ljust(80) + plain.read_bytes()[80:])
    np.testing.assert_array_equal(geo.read_stl(tricky)[1], geo.read_stl(plain)[1])


def test_binary_stl_with_a_wrong_triangle_count(tmp_path):
    vertices, faces = geo.box_mesh(np.ones(3))
    path = tmp_path / "zero_count.stl"
    geo.write_stl(path, vertices, faces)
    raw = bytearray(path.read_bytes())
    raw[80:84] = (0).to_bytes(4, "little")
    path.write_bytes(bytes(raw))
    assert geo.read_stl(path)[1].shape == (12, 3)


def test_ascii_stl_and_obj(tmp_path):
    ascii_stl = tmp_path / "tet.STL"
    corners = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    tris = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    lines = ["solid tet"]
    for tri in tris:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {corners[i][0]:.6e} {corners[i][1]} {corners[i][2]}" for i in tri]
        lines += ["    endloop", "  endfacet"]
    ascii_stl.write_text("\n".join([*lines, "endsolid tet"]))
    vertices, faces = geo.read_stl(ascii_stl)
    assert vertices.shape == (4, 3) and faces.shape == (4, 3)
    assert geo.signed_volume(vertices, faces) == pytest.approx(1 / 6)

    obj = tmp_path / "square.obj"
    obj.write_text("# a unit square as one quad\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                   "vt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1 -1/1/1\n")
    vertices, faces = geo.read_obj(obj)
    assert vertices.shape == (4, 3)
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3]])


def test_unreadable_formats_name_the_fix(tmp_path):
    with pytest.raises(ModelError, match="inertia"):
        geo.read_mesh(tmp_path / "link.dae")
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(ModelError, match="STL"):
        geo.read_stl(bad)


def test_visual_mesh_applies_scale_pose_and_fused_pose():
    rng = np.random.default_rng(3)
    R_parent_visual = rpy_to_matrix(np.array([0.3, -0.2, 1.1]))
    visual = Visual("box", np.array([0.1, 0.2, -0.3]), R_parent_visual,
                    size=np.array([0.2, 0.1, 0.05]))
    T_link_parent = np.eye(4)
    T_link_parent[:3, :3] = _random_rotation(rng)
    T_link_parent[:3, 3] = [0.5, -0.1, 0.2]
    vertices, faces = geo.visual_mesh(visual, T_link_parent)
    box, _ = geo.box_mesh(np.array([0.2, 0.1, 0.05]))
    expected = (T_link_parent[:3, :3] @ (R_parent_visual @ box.T + visual.xyz_link[:, None])).T
    np.testing.assert_allclose(vertices, expected + T_link_parent[:3, 3], atol=1e-12)
    assert geo.signed_volume(vertices, faces) == pytest.approx(0.2 * 0.1 * 0.05)


def test_mirroring_scale_keeps_faces_outward(tmp_path):
    vertices, faces = geo.box_mesh(np.array([0.2, 0.1, 0.05]))
    path = tmp_path / "part.stl"
    geo.write_stl(path, vertices + 0.5, faces)
    visual = Visual("mesh", np.zeros(3), np.eye(3), mesh=path, scale=np.array([1.0, -1.0, 2.0]))
    mirrored, mirrored_faces = geo.visual_mesh(visual)
    assert np.all(mirrored[:, 1] < 0)
    assert geo.signed_volume(mirrored, mirrored_faces) == pytest.approx(2 * 0.2 * 0.1 * 0.05)


# --------------------------------------------------------------------------- mass properties
def test_box_volume_and_moments_are_exact():
    w, h, d = 0.3, 0.2, 0.07
    vertices, faces = geo.box_mesh(np.array([w, h, d]))
    R = rpy_to_matrix(np.array([0.4, 0.1, -0.7]))
    offset = np.array([1.0, -2.0, 0.5])
    moments = geo.mesh_moments(vertices @ R.T + offset, faces)
    assert moments.closed and moments.volume_uncertainty < 1e-15
    assert moments.volume == pytest.approx(w * h * d, rel=1e-12)
    assert moments.area == pytest.approx(2 * (w * h + h * d + w * d), rel=1e-12)
    np.testing.assert_allclose(moments.volume_centroid, offset, atol=1e-12)
    expected = R @ np.diag([w * w, h * h, d * d]) @ R.T / 12
    np.testing.assert_allclose(moments.volume_covariance, expected, atol=1e-12)


def test_primitive_tessellations_are_closed_and_outward():
    radius, length, n = 0.04, 0.3, 32
    moments = geo.mesh_moments(*geo.cylinder_mesh(radius, length, n))
    assert moments.closed
    prism = 0.5 * n * radius**2 * np.sin(2 * np.pi / n) * length
    assert moments.volume == pytest.approx(prism, rel=1e-12)
    np.testing.assert_allclose(moments.volume_centroid, 0.0, atol=1e-15)
    sphere = geo.mesh_moments(*geo.uv_sphere(48, 96))
    assert sphere.closed
    assert sphere.volume == pytest.approx(4 / 3 * np.pi, rel=0.005)
    assert sphere.volume < 4 / 3 * np.pi  # inscribed


def test_open_mesh_is_not_closed():
    vertices, faces = geo.box_mesh(np.array([0.3, 0.2, 0.1]))
    moments = geo.mesh_moments(vertices, faces[2:])  # one face of the box removed
    assert not moments.closed
    _, used = geo.fit_ellipsoid(vertices, faces[2:], "solid")
    assert used == "shell (mesh not closed)"


def test_moment_fits_recover_a_tessellated_ellipsoid():
    rng = np.random.default_rng(4)
    truth = geo.Ellipsoid(np.array([0.05, 0.0, -0.1]), _random_rotation(rng),
                          np.array([0.2, 0.1, 0.05]))
    vertices, faces = truth.tessellate(64, 128)
    for method in ("solid", "solid-raw", "shell", "enclosing"):
        fitted, used = geo.fit_ellipsoid(vertices, faces, method)
        assert used == method
        # The thin-shell rule a = √(3 λ) is exact for spheres only: it flattens axis ratios.
        rtol = 0.2 if method == "shell" else 0.02
        np.testing.assert_allclose(fitted.semi_axes, truth.semi_axes, rtol=rtol)
        np.testing.assert_allclose(fitted.center, truth.center, atol=1e-3)
        np.testing.assert_allclose(np.abs(fitted.rotation.T @ truth.rotation), np.eye(3),
                                   atol=0.02)
    enclosing, _ = geo.fit_ellipsoid(vertices, faces, "enclosing")
    assert enclosing.contains(vertices).all()


def test_scale_fit_puts_the_surface_on_the_mesh():
    vertices, faces = geo.uv_sphere(32, 64)
    vertices = 0.08 * vertices
    twice = geo.Ellipsoid(np.zeros(3), np.eye(3), np.full(3, 0.16))
    points, weights = geo.surface_samples(vertices, faces)
    fitted = geo.fit_scale_to_surface(twice, points, weights)
    np.testing.assert_allclose(fitted.semi_axes, 0.08, rtol=0.005)


def test_inertia_rule_recovers_a_solid_ellipsoid():
    rng = np.random.default_rng(5)
    for _ in range(10):
        semi_axes = rng.uniform(0.02, 0.3, size=3)
        mass = rng.uniform(0.1, 20.0)
        R_link_ellipsoid = _random_rotation(rng)
        a2 = semi_axes**2
        principal = mass / 5 * np.array([a2[1] + a2[2], a2[0] + a2[2], a2[0] + a2[1]])
        inertia = R_link_ellipsoid @ np.diag(principal) @ R_link_ellipsoid.T
        com = rng.normal(scale=0.1, size=3)
        ellipsoid = geo.ellipsoid_from_inertia(mass, com, inertia)
        order = np.argsort(semi_axes)[::-1]
        np.testing.assert_allclose(ellipsoid.semi_axes, semi_axes[order], rtol=1e-9)
        np.testing.assert_allclose(ellipsoid.center, com)
        alignment = np.abs(ellipsoid.rotation.T @ R_link_ellipsoid[:, order])
        np.testing.assert_allclose(alignment, np.eye(3), atol=1e-6)


def test_inertia_rule_clamps_degenerate_tensors():
    # I_xx > I_yy + I_zz violates the triangle inequality: a² < 0 → clamped.
    ellipsoid = geo.ellipsoid_from_inertia(1.0, np.zeros(3), np.diag([0.05, 0.01, 0.02]))
    assert ellipsoid.semi_axes.min() == pytest.approx(geo.MIN_SEMI_AXIS)
    with pytest.raises(ModelError, match="positive mass"):
        geo.ellipsoid_from_inertia(0.0, np.zeros(3), np.eye(3))


# --------------------------------------------------------------------------- ray casting
def _box_slab(half: np.ndarray, point: np.ndarray, direction: np.ndarray) -> list[float]:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - point) / direction
        t2 = (half - point) / direction
    enter, leave = np.max(np.minimum(t1, t2)), np.min(np.maximum(t1, t2))
    return [enter, leave] if enter < leave else []


def test_ray_mesh_matches_the_analytic_box():
    rng = np.random.default_rng(6)
    half = np.array([0.15, 0.1, 0.05])
    vertices, faces = geo.box_mesh(2 * half)
    caster = geo.MeshRaycaster(vertices, faces, leaf_size=2)
    # Half the lines through a point inside the box (two crossings), half anywhere.
    points = np.vstack([rng.uniform(-half, half, size=(200, 3)),
                        rng.uniform(-0.3, 0.3, size=(200, 3))])
    directions = rng.normal(size=(400, 3))
    batched = caster.intersect_lines(points, directions)
    n_hit = 0
    for k in range(len(points)):
        expected = _box_slab(half, points[k], directions[k])
        brute = geo.intersect_line_mesh(vertices, faces, points[k], directions[k])
        fast = batched[k][np.isfinite(batched[k])]
        np.testing.assert_allclose(brute, expected, atol=1e-12)
        np.testing.assert_allclose(fast, expected, atol=1e-12)
        n_hit += bool(expected)
    assert 200 <= n_hit < 380
    # Through two opposite corners: each corner touches 3–6 triangles, reported once.
    corner_hits = geo.intersect_line_mesh(vertices, faces, np.zeros(3), half)
    np.testing.assert_allclose(corner_hits, [-1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(caster.intersect_line(np.zeros(3), half), [-1.0, 1.0],
                               atol=1e-12)
    assert caster.intersect_lines(points[:3], np.zeros((3, 3))).shape == (3, 0)


def test_ray_mesh_matches_a_fine_sphere():
    rng = np.random.default_rng(7)
    radius = 0.1
    vertices, faces = geo.uv_sphere(64, 128)
    vertices = radius * vertices
    sphere = geo.Ellipsoid(np.zeros(3), np.eye(3), np.full(3, radius))
    caster = geo.MeshRaycaster(vertices, faces)
    points = rng.uniform(-0.15, 0.15, size=(500, 3))
    directions = _unit(rng, 500)
    s1, s2 = sphere.intersect_line(points, directions)
    hits = caster.intersect_lines(points, directions)
    # Chord sagitta of the 64 × 128 grid: r (1 − cos(π / 64)) ≈ 0.12 mm; grazing lines aside.
    _, level = sphere.closest_approach(points, directions)
    clear = level < -0.05
    assert clear.sum() > 150
    np.testing.assert_array_equal(np.isfinite(hits[clear]).sum(axis=1), 2)
    np.testing.assert_allclose(hits[clear, 0], s1[clear], atol=2e-3)
    np.testing.assert_allclose(hits[clear, 1], s2[clear], atol=2e-3)
    miss = level > 0.05
    assert not np.isfinite(hits[miss]).any()


# --------------------------------------------------------------------------- robots
@pytest.fixture(scope="module")
def g1_geometry(g1):
    return g1.geometry


def test_g1_every_searched_link_has_a_sane_ellipsoid(g1, g1_geometry):
    """Ranges for G1 (measured: coverage 0.11–0.53, volume ratio 0.50–8.2, mean vertex
    distance 1.5–18 mm): coverage in [0.05, 0.9] (a surface fit leaves part of the mesh on
    either side), volume ratio in [0.3, 12] (the wrist-roll meshes are thin hollow shells,
    8.2), mean vertex-to-surface distance below 3 cm."""
    assert set(g1_geometry) >= set(g1.search_links)
    for name, link in g1_geometry.items():
        assert link.source == "mesh" and link.fit == "solid", name
        assert 0.05 <= link.coverage <= 0.9, (name, link.coverage)
        assert 0.3 <= link.volume_ratio <= 12.0, (name, link.volume_ratio)
        assert link.mesh_volume > 0
        assert link.surface_distance < 0.03, (name, link.surface_distance)
    for name in ("torso_link", "pelvis"):
        semi_axes = g1_geometry[name].ellipsoid.semi_axes
        assert np.all((semi_axes > 0.03) & (semi_axes < 0.30)), (name, semi_axes)


def test_g1_geometry_is_mirror_symmetric(g1_geometry):
    # G1 has separate left and right meshes; in their link frames they mirror in y.
    for left in ("left_knee_link", "left_shoulder_roll_link", "left_ankle_roll_link"):
        a = g1_geometry[left].ellipsoid
        b = g1_geometry[left.replace("left", "right")].ellipsoid
        np.testing.assert_allclose(b.center, a.center * [1, -1, 1], atol=2e-3)
        np.testing.assert_allclose(b.semi_axes, a.semi_axes, rtol=0.03)


def test_g1_torso_includes_its_fused_head(g1, g1_geometry):
    torso = g1_geometry["torso_link"]
    link = g1.link("torso_link")
    head = g1.visuals["head_link"][0]
    T_link_head = link.T_link_fused[link.fused.index("head_link")]
    head_vertices, _ = geo.visual_mesh(head, T_link_head)
    found = {tuple(v) for v in np.round(torso.vertices, 9)}
    assert all(tuple(v) in found for v in np.round(head_vertices[::97], 9))
    assert torso.vertices[:, 2].max() == pytest.approx(head_vertices[:, 2].max())


def test_g1_mesh_raycaster_agrees_with_brute_force(g1_geometry):
    rng = np.random.default_rng(8)
    pelvis = g1_geometry["pelvis"]
    points = pelvis.ellipsoid.center + rng.normal(scale=0.05, size=(25, 3))
    directions = rng.normal(size=(25, 3))
    batched = pelvis.intersect_lines(points, directions)
    assert np.isfinite(batched).sum() > 25
    for k in range(len(points)):
        brute = geo.intersect_line_mesh(pelvis.vertices, pelvis.faces, points[k], directions[k])
        np.testing.assert_allclose(batched[k][np.isfinite(batched[k])], brute, atol=1e-12)


def test_moments_match_mujoco_mesh_inertia(g1):
    """MuJoCo fits an ellipsoid geom to a mesh by its inertia box (half-sizes √(3 λ)) and
    places it at the mesh's centre of mass: an independent check of the STL reader and the
    polyhedral integrals (solid-equivalent semi-axes are √(5/3) times those half-sizes)."""
    mujoco = pytest.importorskip("mujoco")
    path = next(v.mesh for v in g1.visuals["left_knee_link"] if v.mesh is not None)
    spec = mujoco.MjSpec()
    mesh = spec.add_mesh(name="knee", file=str(path))
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_EXACT
    body = spec.worldbody.add_body(name="knee")
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, meshname="knee")
    model = spec.compile()
    vertices, faces = geo.read_stl(path)
    ellipsoid, _ = geo.fit_ellipsoid(vertices, faces, "solid-raw")
    np.testing.assert_allclose(np.sort(ellipsoid.semi_axes),
                               np.sort(model.geom_size[0]) * np.sqrt(5 / 3), rtol=1e-4)
    np.testing.assert_allclose(ellipsoid.center, model.geom_pos[0], atol=1e-6)


def test_talos_mirrored_links_and_open_meshes(robots):
    geometry = robots["talos"].geometry
    assert set(geometry) >= set(robots["talos"].search_links)
    for name, link in geometry.items():
        assert link.source == "mesh", name
        if link.fit == "solid":
            assert link.mesh_volume > 0 and np.isfinite(link.volume_ratio), name
        else:
            assert link.fit == "shell (mesh not closed)" and np.isnan(link.volume_ratio), name
    left, right = geometry["arm_left_4_link"], geometry["arm_right_4_link"]
    assert right.mesh_volume == pytest.approx(left.mesh_volume, rel=1e-9)
    np.testing.assert_allclose(right.ellipsoid.center, left.ellipsoid.center * [1, -1, 1],
                               atol=1e-9)


def test_icub_uses_the_inertia_rule(robots):
    icub = robots["icub"]
    geometry = icub.geometry
    assert set(geometry) >= set(icub.search_links)
    for name, link in geometry.items():
        assert link.source == "inertia" and link.fit == "inertia", name
        assert np.isnan(link.coverage) and np.isnan(link.volume_ratio), name
        inertia = icub.model.inertias[icub.link(name).joint_id]
        np.testing.assert_allclose(link.ellipsoid.center, inertia.lever)
        np.testing.assert_allclose(link.ellipsoid.level(link.vertices), 0.0, atol=1e-9)
        assert np.all(link.ellipsoid.semi_axes >= geo.MIN_SEMI_AXIS)
