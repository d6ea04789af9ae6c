"""A small synthetic dataset folder that follows DESIGN.md's schemas, for the report tests.

The G1 stands (joints at neutral, a slight sway), two pulls act: on the torso for
1.0–2.5 s and on the left knee link for 3.5–5.0 s, each at a point on the link's
ellipsoid, pointing out of it. The estimates are the truth plus noise and a few wrong
links; the events table summarizes them. Nothing here calls the pipeline.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from virtualskin.models.robot import RobotModel
from virtualskin.reports.robot_plot import link_poses, standing_configuration

PULLS = (("torso_link", 1.0, 2.5, np.array([0.3, 0.6, 0.75]), 30.0),
         ("left_knee_link", 3.5, 5.0, np.array([0.2, 0.9, -0.4]), 25.0))
"""(link, start [s], end [s], direction of the point from the ellipsoid centre, |F| [N])."""


def surface_point(robot: RobotModel, link: str, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A point on ``link``'s ellipsoid (link frame) and the outward unit normal there."""
    e = robot.geometry[link].ellipsoid
    u = direction / np.linalg.norm(direction)
    p_e = u * e.semi_axes
    scale = 1.0 / np.sqrt(np.sum((p_e / e.semi_axes) ** 2))
    p_e = p_e * scale
    normal_e = p_e / e.semi_axes**2
    normal_e /= np.linalg.norm(normal_e)
    return e.rotation @ p_e + e.center, e.rotation @ normal_e


def write_synthetic_dataset(path: Path, robot: RobotModel, *,
                            variants: Sequence[str] = ("dynamic",), truth: bool = True,
                            rate: float = 50.0, duration: float = 6.0, seed: int = 0,
                            pulls: int = len(PULLS)) -> Path:
    """Write ``signals.parquet``, ``meta.json``, per variant estimates/events/metrics/params,
    and one cache manifest into ``path``; returns ``path``. ``pulls``: how many of ``PULLS``
    act (the first ones)."""
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True, exist_ok=True)
    t = np.arange(0.0, duration, 1.0 / rate)
    n = len(t)
    q0 = standing_configuration(robot)
    poses = link_poses(robot, q0)
    signals: dict[str, np.ndarray] = {"t": t, "stamp_ns": (t * 1e9).astype(np.int64)}
    for k, joint in enumerate(robot.joint_names):
        signals[f"q.{joint}"] = q0[7 + k] + 0.01 * np.sin(2 * np.pi * 0.3 * t + k)
        signals[f"dq.{joint}"] = np.zeros(n)
        signals[f"tau.{joint}"] = np.zeros(n)
    for sensor in robot.config.ft_sensors:
        for axis in ("fx", "fy", "fz", "tx", "ty", "tz"):
            signals[f"ft.{sensor.name}.{axis}"] = np.zeros(n)
    for axis in ("ax", "ay", "az", "wx", "wy", "wz", "qw", "qx", "qy", "qz"):
        signals[f"imu.{axis}"] = np.full(n, 1.0 if axis == "qw" else 0.0)
    # a slight base drift of the estimate against the truth: the report must map truth points
    for prefix, dx in (("base", 0.01), ("truth.base", 0.0)):
        if prefix == "truth.base" and not truth:
            continue
        signals[f"{prefix}.px"] = q0[0] + dx + 0 * t
        signals[f"{prefix}.py"] = q0[1] + 0 * t
        signals[f"{prefix}.pz"] = q0[2] + 0 * t
        signals[f"{prefix}.qw"] = np.ones(n)
        for c in ("qx", "qy", "qz", "vx", "vy", "vz", "wx", "wy", "wz"):
            signals[f"{prefix}.{c}"] = np.zeros(n)
    force = np.zeros((n, 3))
    point = np.zeros((n, 3))
    links = np.array([""] * n, dtype=object)
    for link, t0, t1, direction, magnitude in PULLS[:pulls]:
        p_link, normal_link = surface_point(robot, link, direction)
        T = poses[link]
        on = (t >= t0) & (t < t1)
        force[on] = magnitude * (T.rotation @ normal_link)
        point[on] = T.rotation @ p_link + T.translation
        links[on] = link
    if truth:
        for i, c in enumerate("xyz"):
            signals[f"truth.f{c}"] = force[:, i]
            signals[f"truth.p{c}"] = point[:, i]
        signals["truth.link"] = links
    pd.DataFrame(signals).to_parquet(path / "signals.parquet")
    meta = {"format": "virtualskin-dataset", "format_version": 1, "virtualskin_version": "0.1.0",
            "joints": list(robot.joint_names),
            "ft_sensors": [{"name": s.name, "frame": s.frame, "topic": s.topic, "sign": s.sign}
                           for s in robot.config.ft_sensors],
            "streams": {},
            "source": {"path": "/logs/synthetic.mcap", "format": "mcap", "sha256": "0" * 64},
            "robot": {"name": robot.name, "config": None, "sha256": "ab" * 32},
            "clock": {"rate_hz": rate, "rows": n, "duration_s": float(t[-1])}, "gaps": []}
    if truth:
        meta["truth"] = {"payload": None}
    (path / "meta.json").write_text(json.dumps(meta))
    for v, variant in enumerate(variants):
        noise = 1.0 + v
        f_est = force + rng.normal(0, noise, (n, 3))
        est_links = links.copy()
        flip = (est_links == "left_knee_link") & (rng.random(n) < 0.05 * (1 + v))
        est_links[flip] = "left_hip_yaw_link"
        p_world = np.zeros((n, 3))
        p_link = np.full((n, 3), np.nan)
        for link in [p[0] for p in PULLS] + ["left_hip_yaw_link"]:
            sel = est_links == link
            T = poses[link]
            noisy = point[sel] + rng.normal(0, 0.005, (int(sel.sum()), 3))
            p_link[sel] = (noisy - T.translation) @ T.rotation
            # the estimator's world is offset by its base drift (+1 cm in x)
            p_world[sel] = noisy + np.array([0.01, 0.0, 0.0])
        estimates = pd.DataFrame({
            "t": t, "fx": f_est[:, 0], "fy": f_est[:, 1], "fz": f_est[:, 2],
            "link": est_links.astype(str), "px": p_world[:, 0], "py": p_world[:, 1],
            "pz": p_world[:, 2], "lx": p_link[:, 0], "ly": p_link[:, 1], "lz": p_link[:, 2],
            "link_raw": est_links.astype(str), "cost": rng.random(n) * 0.01,
            "margin": np.where(est_links != "", 0.02 + rng.random(n) * 0.05, np.nan),
            "contact": est_links != "", "mx": np.zeros(n), "my": np.zeros(n), "mz": np.zeros(n),
        })
        estimates.to_parquet(path / f"estimates-{variant}.parquet")
        rows = []
        for link, t0, t1, *_ in PULLS[:pulls]:
            sel = (t >= t0) & (t < t1) & (est_links == link)
            rows.append({"start": t0, "end": t1, "duration": t1 - t0, "link": link,
                         "force_mean_n": float(np.linalg.norm(f_est[sel], axis=1).mean()),
                         **{f"f{c}": float(f_est[sel, i].mean()) for i, c in enumerate("xyz")},
                         **{f"p{c}": float(p_world[sel, i].mean()) for i, c in enumerate("xyz")},
                         **{f"l{c}": float(p_link[sel, i].mean()) for i, c in enumerate("xyz")}})
        pd.DataFrame(rows).to_parquet(path / f"events-{variant}.parquet")
        (path / f"estimates-{variant}.json").write_text(json.dumps(
            {"variant": variant, "label": variant, "robot": robot.name,
             "params": {"accel": {"weights": "default"},
                        "locate": {"contact": "pull", "geometry": "ellipsoid"},
                        "track": {"on_n": 5.0, "off_n": 3.0}},
             "stages": {stage: f"{stage}-{variant}-0123456789abcdef"
                        for stage in ("state", "accel", "wrench", "locate", "track")},
             "warnings": []}))
        if truth:
            (path / f"metrics-{variant}.json").write_text(json.dumps(
                {"force_rms": 1.7 * noise, "link_accuracy": 0.97 - 0.05 * v,
                 "point_error_median": 0.006, "events": {"matched": 2, "missed": 0}}))
    cache = path / "cache"
    cache.mkdir(exist_ok=True)
    for stage in ("state", "accel", "wrench", "locate", "track"):
        (cache / f"{stage}-dynamic.json").write_text(json.dumps(
            {"stage": stage, "key": f"{stage}0123456789abcdef", "params": {}}))
    return path
