"""3-D drawings of a robot: its links' meshes and ellipsoids in a pose (matplotlib)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from virtualskin.errors import ReportError
from virtualskin.files import Marker, atomic_write, check_output
from virtualskin.models import kinematics
from virtualskin.models.conventions import (
    FloatArray,
    quat_normalize,
    quat_wxyz_to_matrix,
    quat_wxyz_to_xyzw,
)
from virtualskin.pipeline.stages.observability import analyse, observability_poses

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from virtualskin.models.geometry import Ellipsoid
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline.stages.observability import Observability


def standing_configuration(robot: RobotModel) -> FloatArray:
    """Neutral joints with the base raised so that the lowest foot point touches z = 0."""
    q = robot.neutral_q()
    poses = link_poses(robot, q)
    lowest = np.inf
    for contact in robot.config.contacts:
        link = robot.link_of_frame(contact.frame)
        T_world_link = poses[link.name]
        geo = robot.geometry.get(link.name)
        points = geo.vertices if geo is not None and len(geo.vertices) else np.zeros((1, 3))
        z = (points @ T_world_link.rotation.T + T_world_link.translation)[:, 2]
        lowest = min(lowest, float(z.min()))
    q[2] -= lowest
    return q


def link_poses(robot: RobotModel, q: FloatArray) -> dict[str, pin.SE3]:
    """``T_world_link`` of every link at configuration ``q`` ``(nq,)`` (Pinocchio order)."""
    names = tuple(link.name for link in robot.links)
    R, p = kinematics.link_poses(robot, np.asarray(q, dtype=float)[None], names)
    return {name: pin.SE3(R[0, k], p[0, k]) for k, name in enumerate(names)}


def draw_robot(ax: Any, robot: RobotModel, q: FloatArray, *,
               highlight: Sequence[str] | Mapping[str, str] = (), show_ellipsoids: bool = True,
               mesh_points: int = 400, ellipsoid_alpha: float = 0.18,
               skeleton: bool = False, resolution: int = 24, clip: bool = False,
               near: tuple[FloatArray, float] | None = None) -> None:
    """Draw the robot on a 3-D axis: mesh vertices as grey dots, ellipsoids as surfaces.

    ``highlight``: link names drawn in red (e.g. the link a force was attributed to), or a
    mapping link name -> matplotlib colour. ``skeleton``: also draw the kinematic tree as
    lines between joint origins. ``resolution``: ellipsoid tessellation (longitude steps).
    ``clip``: hide what lies outside the axis limits (set the limits first; for close-ups).
    ``near``: ``(centre (3,), radius)`` world [m]: draw only links whose ellipsoid reaches
    into that ball (close-ups; saves most of the drawing time).
    """
    extra = {"axlim_clip": True} if clip else {}
    colours = dict(highlight) if isinstance(highlight, Mapping) else \
        dict.fromkeys(highlight, "tab:red")
    rng = np.random.default_rng(0)
    poses = link_poses(robot, q)
    for name, geo in robot.geometry.items():
        T = poses[name]
        R, p = T.rotation, T.translation
        if near is not None:
            centre_world = R @ geo.ellipsoid.center + p
            reach = float(np.max(geo.ellipsoid.semi_axes)) + near[1]
            if np.linalg.norm(centre_world - np.asarray(near[0])) > reach:
                continue
        if len(geo.vertices) and geo.source == "mesh" and mesh_points > 0:
            pick = geo.vertices
            if len(pick) > mesh_points:
                pick = pick[rng.choice(len(pick), mesh_points, replace=False)]
            world = pick @ R.T + p
            # markers of one line, not a scatter: PDF backends draw them as one repeated
            # symbol, ten times faster than a collection of per-point paths
            ax.plot(world[:, 0], world[:, 1], world[:, 2], linestyle="none", marker=".",
                    markersize=1.0, markeredgewidth=0, color="0.4", alpha=0.6, **extra)
        if show_ellipsoids or name in colours:
            world = ellipsoid_surface(geo.ellipsoid, T.homogeneous, resolution)
            hot = name in colours
            ax.plot_surface(world[..., 0], world[..., 1], world[..., 2],
                            color=colours.get(name, "tab:blue"),
                            alpha=0.45 if hot else ellipsoid_alpha, linewidth=0, shade=True,
                            **extra)
    if skeleton:
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, q)
        for joint_id in range(2, robot.model.njoints):
            parent = robot.model.parents[joint_id]
            a, b = data.oMi[parent].translation, data.oMi[joint_id].translation
            ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], color="0.25", linewidth=0.8,
                    **extra)


def ellipsoid_surface(ellipsoid: Ellipsoid, T_world_link: FloatArray, resolution: int = 24
                      ) -> FloatArray:
    """Grid ``(resolution // 2, resolution, 3)`` of world points [m] on a link's ellipsoid.

    ``T_world_link``: ``(4, 4)`` pose of the link frame the ellipsoid is given in.
    """
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, resolution),
                       np.linspace(0, np.pi, max(resolution // 2, 3)))
    unit = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    local = (unit * ellipsoid.semi_axes) @ ellipsoid.rotation.T + ellipsoid.center
    return np.asarray(local @ T_world_link[:3, :3].T + T_world_link[:3, 3])


def configuration_from_row(robot: RobotModel, row: Mapping[str, Any], base: str = "base"
                           ) -> FloatArray:
    """Pinocchio ``q`` ``(nq,)`` from one dataset row: ``q.<joint>`` and ``<base>.p*/q*``.

    ``base``: column prefix of the floating-base pose, ``"base"`` (the robot's own estimate)
    or ``"truth.base"``. A missing base pose leaves the base standing on z = 0 (joint
    columns still apply); a missing joint column raises ``ReportError`` naming it.
    """
    q = standing_configuration(robot)
    for k, joint in enumerate(robot.joint_names):
        column = f"q.{joint}"
        if column not in row:
            raise ReportError(f"dataset has no column '{column}' (robot {robot.name}); "
                              "a dataset's joint columns must follow the robot's joints")
        q[7 + k] = float(row[column])
    if f"{base}.px" in row:
        q[0:3] = [float(row[f"{base}.{c}"]) for c in ("px", "py", "pz")]
        quat_wxyz = np.array([float(row[f"{base}.{c}"]) for c in ("qw", "qx", "qy", "qz")])
        q[3:7] = quat_normalize(quat_wxyz_to_xyzw(quat_wxyz))
    return q


def configurations(robot: RobotModel, rows: Any, base: str = "base") -> FloatArray:
    """Pinocchio ``q`` ``(N, nq)`` of every row of a signals frame ``rows``, as
    ``configuration_from_row`` makes it for one row (same columns, same fallbacks)."""
    n = len(rows)
    q = np.repeat(standing_configuration(robot)[None], n, axis=0)
    columns = [f"q.{joint}" for joint in robot.joint_names]
    missing = [c for c in columns if c not in rows.columns]
    if missing:
        raise ReportError(f"dataset has no column '{missing[0]}' (robot {robot.name}); "
                          "a dataset's joint columns must follow the robot's joints")
    q[:, 7:7 + len(columns)] = rows[columns].to_numpy(dtype=float)
    if f"{base}.px" in rows.columns:
        q[:, 0:3] = rows[[f"{base}.{c}" for c in ("px", "py", "pz")]].to_numpy(dtype=float)
        quat_wxyz = rows[[f"{base}.{c}" for c in ("qw", "qx", "qy", "qz")]].to_numpy(dtype=float)
        q[:, 3:7] = quat_normalize(quat_wxyz_to_xyzw(quat_wxyz))
    return q


def points_in_link(robot: RobotModel, rows: Any, link: str, point_world: FloatArray,
                   base: str = "base") -> FloatArray:
    """``(N, 3)`` world points [m] ``point_world`` of the rows of a signals frame ``rows``
    expressed in ``link``'s frame at each row's configuration (``configurations``)."""
    R, p = kinematics.link_poses(robot, configurations(robot, rows, base), (link,))
    return np.asarray(np.einsum("nji,nj->ni", R[:, 0], np.asarray(point_world) - p[:, 0]))


def base_pose_from_row(row: Mapping[str, Any], base: str = "base") -> FloatArray | None:
    """``T_world_base`` ``(4, 4)`` from a row's ``<base>.px py pz qw qx qy qz``; None if absent."""
    if f"{base}.px" not in row:
        return None
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(np.array([float(row[f"{base}.{c}"])
                                              for c in ("qw", "qx", "qy", "qz")]))
    T[:3, 3] = [float(row[f"{base}.{c}"]) for c in ("px", "py", "pz")]
    return T


def set_equal_3d(ax: Any, points: FloatArray, margin: float = 0.05) -> None:
    """Equal scaling on a 3-D axis around ``points`` ``(N, 3)`` [m]."""
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    centre, half = (lo + hi) / 2, float(np.max(hi - lo)) / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def robot_points(robot: RobotModel, q: FloatArray) -> FloatArray:
    """Every mesh vertex and ellipsoid extreme of the robot at ``q`` in world [m] (for limits)."""
    poses = link_poses(robot, q)
    chunks = []
    for name, geo in robot.geometry.items():
        T = poses[name]
        e = geo.ellipsoid
        extremes = np.concatenate([e.center + e.rotation * e.semi_axes,
                                   e.center - e.rotation * e.semi_axes], axis=1).T
        chunks.append(extremes @ T.rotation.T + T.translation)
    return np.concatenate(chunks)


PLOT_SUFFIXES = (".png", ".pdf")
"""The formats of ``robot show --plot``, by file suffix."""

PLOT_SOFTWARE = "virtualskin"
"""The mark of a figure virtualskin wrote: PNG ``Software`` text chunk, PDF ``/Creator``."""


def _is_virtualskin_figure(path: Path) -> bool:
    """Whether ``path`` is a PNG or PDF this module wrote (its mark in the file's metadata):
    a PNG whose first kilobytes hold a ``Software`` tEXt chunk naming virtualskin, or a PDF
    whose info dictionary (its last 64 kB) names virtualskin as ``/Creator``."""
    if path.is_symlink() or not path.is_file():
        return False
    with path.open("rb") as stream:
        head = stream.read(4096)
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            return b"tEXtSoftware\x00" + PLOT_SOFTWARE.encode() in head
        if not head.startswith(b"%PDF-"):
            return False
        stream.seek(max(0, path.stat().st_size - (1 << 16)))
        return f"/Creator ({PLOT_SOFTWARE}".encode() in stream.read()


FIGURE_MARKER = Marker("figure", f"PNG Software / PDF Creator '{PLOT_SOFTWARE}'",
                       _is_virtualskin_figure)
"""What ``robot show --plot`` may replace: only a figure that virtualskin wrote."""


def save_plot(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` to ``path`` (PNG or PDF by suffix, ``PLOT_SUFFIXES``) with virtualskin's
    mark, atomically (temporary file, then rename), replacing only a figure virtualskin
    wrote (``FIGURE_MARKER``). Raises ``ReportError`` for another suffix, ``OutputError``
    for an output it may not replace."""
    given = Path(path)
    suffix = given.suffix.lower()
    if suffix not in PLOT_SUFFIXES:
        raise ReportError(f"plot '{given}': unknown format '{given.suffix or '(none)'}'; "
                          "choose " + " or ".join(PLOT_SUFFIXES))
    target = check_output(given, FIGURE_MARKER, overwrite=True)
    metadata = ({"Software": PLOT_SOFTWARE} if suffix == ".png"
                else {"Creator": PLOT_SOFTWARE})

    def write(tmp: Path) -> None:
        fig.savefig(tmp, dpi=dpi, format=suffix[1:], metadata=metadata)

    atomic_write(target, write)
    return target


def _two_views(robot: RobotModel, q: FloatArray, colours: Mapping[str, str] | None = None,
               show_ellipsoids: bool = True, size: tuple[float, float] = (11, 7)) -> Figure:
    """A figure ``size`` [in] with the robot at ``q``, front and side views (``colours``:
    link -> colour)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    points = robot_points(robot, q)
    for k, (elev, azim, title) in enumerate(((12, 0, "front"), (12, -90, "side"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        draw_robot(ax, robot, q, highlight=colours or (), show_ellipsoids=show_ellipsoids)
        set_equal_3d(ax, points)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(f"{robot.name}: {title} view")
    return fig


def plot_robot(robot: RobotModel, path: str | Path) -> Path:
    """Write a figure (PNG or PDF, ``save_plot``) of the robot standing, front and side
    views, with its link ellipsoids."""
    q = standing_configuration(robot)
    fig = _two_views(robot, q)
    source = "fitted to visual meshes" if robot.config.geometry == "mesh" else \
        "from URDF inertias"
    fig.suptitle(f"{robot.name}, {robot.mass:.1f} kg, {len(robot.geometry)} searched links; "
                 f"ellipsoids {source}")
    fig.tight_layout()
    return save_plot(fig, path)


OBSERVABILITY_COLOURS = {
    "observable": "tab:green",
    "explains unobservable": "tab:orange",
    "unobservable": "tab:red",
}
"""Colour of each class of link on the observability figure: observable; observable but
explaining every contact of an unobservable link (a best fit there may be such a contact:
G1's pelvis in double support); unobservable."""


def observability_classes(result: Observability) -> dict[str, str]:
    """Link -> its ``OBSERVABILITY_COLOURS`` class."""
    observable = result.observable()
    out = {}
    for link in result.links:
        if not observable[link]:
            out[link] = "unobservable"
        elif any(not observable[k] for k in result.explained(link)):
            out[link] = "explains unobservable"
        else:
            out[link] = "observable"
    return out


def observability_figure(robot: RobotModel, result: Observability,
                         size: tuple[float, float] = (11, 7)) -> Figure:
    """The body in the analysis's standing pose (``observability_poses``' first), front and
    side, each searched link coloured by its observability class
    (``observability_classes``), with a legend and the stance; ``size`` [in]."""
    from matplotlib.patches import Patch

    q = observability_poses(robot, 1)[0]
    classes = observability_classes(result)
    colours = {link: OBSERVABILITY_COLOURS[kind] for link, kind in classes.items()}
    figure = _two_views(robot, q, colours, show_ellipsoids=False, size=size)
    counts = {kind: sum(1 for c in classes.values() if c == kind)
              for kind in OBSERVABILITY_COLOURS}
    handles = [Patch(color=colour, alpha=0.6, label=f"{kind} ({counts[kind]})")
               for kind, colour in OBSERVABILITY_COLOURS.items()]
    figure.legend(handles=handles, loc="lower center", ncol=3, frameon=False)
    stance = "+".join(result.stance) or "no contact"
    unknown = "+".join(result.unknown) or "none"
    figure.suptitle(f"{robot.name}: observable links in stance {stance} "
                    f"(unknown foot wrenches: {unknown}; {result.n_poses} poses)")
    return figure


def plot_observability(robot: RobotModel, result: Observability, path: str | Path) -> Path:
    """Write the observability figure (``observability_figure``) to ``path`` (``save_plot``)."""
    fig = observability_figure(robot, result)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.92, bottom=0.08, wspace=0.05)
    return save_plot(fig, path)


def unsensed_contacts(robot: RobotModel) -> tuple[str, ...]:
    """The robot's contacts that no F/T sensor measures (their wrenches are unknowns)."""
    sensed = {sensor.contact for sensor in robot.config.ft_sensors}
    return tuple(c.name for c in robot.config.contacts if c.name not in sensed)


def events_stance(events: Sequence[Any]) -> str:
    """The stance most events were estimated under (the events tables' ``stance`` column,
    the first table's majority), or ``"both"`` (double support) without one."""
    for table in events:
        if "stance" in getattr(table, "columns", ()) and len(table):
            counts = table["stance"].astype(str).value_counts()
            return str(counts.index[0])
    return "both"


def observability_page(robot: RobotModel, stance: str = "both") -> Figure | None:
    """The report's body page of the observable region (A4 landscape) for ``stance``, or
    None when every contact is measured by F/T (every link observable then: nothing to
    show)."""
    if not unsensed_contacts(robot):
        return None
    result = analyse(robot, stance, point=False)
    fig = observability_figure(robot, result, size=(11.69, 8.27))
    hidden = [link for link, yes in result.observable().items() if not yes]
    note = (f"Red: {len(hidden)} links whose contacts another link (or no contact) explains "
            "exactly, the unknown foot wrenches absorbing the difference; an event there is "
            "flagged unobservable. Orange: observable, but it explains contacts of red links. "
            "docs/without-ft.md.")
    fig.text(0.5, 0.035, note, ha="center", fontsize=7, color="0.25", wrap=True)
    fig.subplots_adjust(left=0.02, right=0.98, top=0.9, bottom=0.1, wspace=0.05)
    return fig
