"""A synthetic dataset folder with two overlapping contacts, for the several-contacts report tests.

The G1 stands still (joints at neutral); a 25 N push on the left forearm acts for
1.0–4.0 s and a 15 N push on the right forearm for 2.0–5.0 s, each at a point of its
link's ellipsoid. The truth has ``truth.<k>.*`` slots (left 0, right 1) and the single
columns (total force, strongest contact's point and link); the estimate has ``c<k>.*`` slots
equal to the truth, seen from a base estimate that is shifted (5 cm, -2 cm) and turned
(10° yaw) against the simulator's world, so a drawing that does not map points through the
base puts them off the links. Poses come from Pinocchio directly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pinocchio as pin

from tests.reports.synthetic import surface_point, write_synthetic_dataset
from virtualskin.data import schema
from virtualskin.models.robot import RobotModel
from virtualskin.reports.robot_plot import standing_configuration

CONTACTS = (("left_elbow_link", 1.0, 4.0, np.array([0.2, 0.9, 0.3]), 25.0),
            ("right_elbow_link", 2.0, 5.0, np.array([0.2, -0.9, 0.3]), 15.0))
"""(link, start [s], end [s], direction of the point from the ellipsoid centre, |F| [N]);
slot k is CONTACTS[k]."""
BASE_SHIFT = np.array([0.05, -0.02, 0.0])
"""[m] the base estimate's position minus the true base's."""
BASE_YAW = np.radians(10.0)
"""[rad] the base estimate's heading minus the true base's."""
METRICS = {"count_right": 0.95, "phantom": 0.01, "truth_slots": 2, "slots": 2,
           "multi_episodes": {"count": 1, "both_right": 1.0, "per_episode": [
               {"truth_links": ["left_elbow_link", "right_elbow_link"], "start": 2.0,
                "end": 3.98, "links": ["left_elbow_link", "right_elbow_link"], "right": True,
                "plateau_samples": 90}]},
           "links_right": 1.0, "force_rel_err_median": 0.042, "point_err_median_m": 0.0123}
"""The ``contacts`` block of the dataset's metrics."""


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def link_pose(robot: RobotModel, q: np.ndarray, link: str) -> tuple[np.ndarray, np.ndarray]:
    """``R_world_link`` (3, 3), ``p_world_link`` (3,) of ``link`` at ``q`` by Pinocchio."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    pose = data.oMf[robot.model.getFrameId(link)]
    return np.array(pose.rotation), np.array(pose.translation)


def write_two_contact_dataset(path: Path, robot: RobotModel, *, events: bool = True) -> Path:
    """Write the dataset into ``path`` (one variant, ``dynamic``); returns ``path``.
    ``events``: with the ``slot`` and ``partners`` columns (else an older events table)."""
    write_synthetic_dataset(path, robot, pulls=0)
    signals = pd.read_parquet(path / "signals.parquet")
    t = signals["t"].to_numpy()
    n = len(t)
    q_true = standing_configuration(robot)
    for k, joint in enumerate(robot.joint_names):
        signals[f"q.{joint}"] = q_true[7 + k]
    # the true base stands at q_true; the estimate's base is shifted and turned
    T_est_true = np.eye(4)
    T_est_true[:3, :3] = _yaw(BASE_YAW)
    T_est_true[:3, 3] = BASE_SHIFT
    R_true_base = np.eye(3)
    p_true_base = q_true[:3]
    R_est_base = T_est_true[:3, :3] @ R_true_base
    p_est_base = T_est_true[:3, :3] @ p_true_base + T_est_true[:3, 3]
    quat = pin.Quaternion(R_est_base)
    for prefix, p_base, wxyz in (("truth.base", p_true_base, (1.0, 0.0, 0.0, 0.0)),
                                 ("base", p_est_base, (quat.w, quat.x, quat.y, quat.z))):
        for i, c in enumerate(("px", "py", "pz")):
            signals[f"{prefix}.{c}"] = p_base[i]
        for value, c in zip(wxyz, ("qw", "qx", "qy", "qz"), strict=True):
            signals[f"{prefix}.{c}"] = value
    total = np.zeros((n, 3))
    strongest = np.zeros(n)
    single_point = np.full((n, 3), np.nan)
    single_link = np.array([""] * n, dtype=object)
    truth: dict[str, np.ndarray] = {}
    est: dict[str, np.ndarray] = {}
    points_link = []
    for k, (link, t0, t1, direction, magnitude) in enumerate(CONTACTS):
        p_link, normal_link = surface_point(robot, link, direction)
        points_link.append(p_link)
        R, p = link_pose(robot, q_true, link)
        on = (t >= t0) & (t < t1)
        force_world = -magnitude * (R @ normal_link)  # a push: into the surface
        point_world = R @ p_link + p
        force = np.where(on[:, None], force_world, 0.0)
        point = np.where(on[:, None], point_world, np.nan)
        names = np.where(on, link, "").astype(object)
        for i, c in enumerate(("fx", "fy", "fz")):
            truth[f"truth.{k}.{c}"] = force[:, i]
        for i, c in enumerate(("px", "py", "pz")):
            truth[f"truth.{k}.{c}"] = point[:, i]
        truth[f"truth.{k}.link"] = names
        point_est = point @ T_est_true[:3, :3].T + T_est_true[:3, 3]
        force_est = force @ T_est_true[:3, :3].T
        est[f"c{k}.link"] = names.astype(str)
        for i, c in enumerate(("fx", "fy", "fz")):
            est[f"c{k}.{c}"] = np.where(on, force_est[:, i], np.nan)
        for i, c in enumerate(("px", "py", "pz")):
            est[f"c{k}.{c}"] = point_est[:, i]
        total += force
        stronger = on & (magnitude > strongest)
        strongest[stronger] = magnitude
        single_point[stronger] = point_world
        single_link[stronger] = link
    for i, c in enumerate(("fx", "fy", "fz")):
        signals[f"truth.{c}"] = total[:, i]
    for i, c in enumerate(("px", "py", "pz")):
        signals[f"truth.{c}"] = single_point[:, i]
    signals["truth.link"] = single_link.astype(str)
    signals = pd.concat([signals, pd.DataFrame(truth)], axis=1)
    signals.to_parquet(path / "signals.parquet")

    estimates = pd.read_parquet(path / "estimates-dynamic.parquet")
    occupied = [est[f"c{k}.link"] != "" for k in range(len(CONTACTS))]
    lowest = np.where(occupied[0], 0, np.where(occupied[1], 1, -1))
    total_est = total @ T_est_true[:3, :3].T
    for i, c in enumerate(("fx", "fy", "fz")):
        estimates[c] = total_est[:, i]
    link = np.where(lowest == 0, est["c0.link"], np.where(lowest == 1, est["c1.link"], ""))
    estimates["link"] = link
    estimates["contact"] = link != ""
    for c in ("px", "py", "pz"):
        estimates[c] = np.where(lowest == 0, est[f"c0.{c}"], est[f"c1.{c}"])
    for i, c in enumerate(("lx", "ly", "lz")):
        estimates[c] = np.select([lowest == 0, lowest == 1],
                                 [points_link[0][i], points_link[1][i]], np.nan)
    estimates["margin"] = np.where(link != "", 0.03, np.nan)
    estimates["cost_link"] = np.where(link != "", 0.001, np.nan)
    estimates["runner_up"] = ""
    estimates[schema.CONTACT_COUNT] = sum(o.astype(np.int64) for o in occupied)
    for name, values in est.items():
        estimates[name] = values
    estimates = estimates[list(schema.estimates_columns(len(CONTACTS)))]
    estimates.to_parquet(path / "estimates-dynamic.parquet")

    rows = []
    for k, (link, t0, *_rest) in enumerate(CONTACTS):
        on = est[f"c{k}.link"] == link
        row = {"start": t0, "end": float(t[on][-1]), "duration": float(t[on][-1]) - t0,
               "link": link, "force_mean_n": float(CONTACTS[k][4]),
               **{f"f{c}": float(est[f"c{k}.f{c}"][on].mean()) for c in "xyz"},
               **{f"p{c}": float(est[f"c{k}.p{c}"][on].mean()) for c in "xyz"},
               **{f"l{c}": float(points_link[k][i]) for i, c in enumerate("xyz")},
               "link_probability": 0.97, "ambiguous": False, "link_set": link}
        if events:
            row |= {"slot": k, "partners": CONTACTS[1 - k][0]}
        rows.append(row)
    pd.DataFrame(rows).to_parquet(path / "events-dynamic.parquet")
    metrics = json.loads((path / "metrics-dynamic.json").read_text())
    metrics["contacts"] = METRICS
    (path / "metrics-dynamic.json").write_text(json.dumps(metrics))
    return path
