"""Joint friction and torque-constant identification: known answers from the model's RNEA, then the simulator.

The synthetic logs: every joint follows a sum of two sines, the base is welded (or sways
with the feet carrying unknown wrenches), the joint torques are Pinocchio's RNEA and the
measured torque is ``τ_m = (τ + offset + coulomb · sign_smooth(dq) + viscous · dq) / scale``
plus white noise, with per-joint parameters drawn around the config's priors.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest

from virtualskin.data import schema
from virtualskin.models.joints import PARAMETERS, JointCalibration, sign_smooth
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.experiments import synthetic_dataset as syn
from virtualskin.pipeline.identify import (
    JointIdentifyParams,
    JointSeries,
    fit_joints,
    free_rows,
    identify_joints_dataset,
)

OFFSET, COULOMB, VISCOUS, SCALE = (PARAMETERS.index(p) for p in PARAMETERS)
SIGN_VELOCITY = 0.01


@pytest.fixture(scope="module")
def stock() -> RobotModel:
    return RobotModel.load("g1-stock")


def draw_truth(robot: RobotModel, seed: int) -> np.ndarray:
    """(nj, 4) offset, Coulomb, viscous, scale: the config's priors × U(0.7, 1.3), offsets
    N(0, 0.2) N·m, scales 1 / (1 + 5 % N(0, 1))."""
    rng = np.random.default_rng(seed)
    nj = len(robot.joint_names)
    cfg = robot.config.joint_torque
    return np.column_stack([
        0.2 * rng.standard_normal(nj),
        np.array([cfg.coulomb_of(j) for j in robot.joint_names]) * rng.uniform(0.7, 1.3, nj),
        np.array([cfg.viscous_of(j) for j in robot.joint_names]) * rng.uniform(0.7, 1.3, nj),
        1.0 / (1.0 + 0.05 * rng.standard_normal(nj)),
    ])


def motion(robot: RobotModel, t: np.ndarray, seed: int, still: tuple[str, ...] = ()):
    """q, dq, ddq (N, nj): two sines per joint (0.15–0.6 Hz) about the middle of its range."""
    rng = np.random.default_rng(seed + 100)
    nj = len(robot.joint_names)
    lo, hi = robot.model.lowerPositionLimit[7:], robot.model.upperPositionLimit[7:]
    mid, amp = 0.5 * (lo + hi), np.minimum(0.35, 0.4 * (hi - lo))
    w = 2 * np.pi * rng.uniform(0.15, 0.6, (nj, 2))
    phase = rng.uniform(0, 2 * np.pi, (nj, 2))
    arg = [w[:, k] * t[:, None] + phase[:, k] for k in range(2)]
    q = mid + 0.5 * amp * (np.sin(arg[0]) + np.sin(arg[1]))
    dq = 0.5 * amp * (w[:, 0] * np.cos(arg[0]) + w[:, 1] * np.cos(arg[1]))
    ddq = -0.5 * amp * (w[:, 0] ** 2 * np.sin(arg[0]) + w[:, 1] ** 2 * np.sin(arg[1]))
    for name in still:
        j = robot.joint_names.index(name)
        q[:, j], dq[:, j], ddq[:, j] = mid[j], 0.0, 0.0
    return q, dq, ddq


def synthetic_series(robot: RobotModel, truth: np.ndarray, support: str = "weld", *, duration: float = 30.0,
                     rate: float = 500.0, noise: float = 0.05, seed: int = 0, still: tuple[str, ...] = (),
                     mass_factor: float | np.ndarray = 1.0) -> JointSeries:
    """A force-free log with exact accelerations (``kernel`` None): ``weld`` the base fixed
    upright; ``feet`` the base rolling ±0.05 rad at 0.3 Hz and both feet carrying the least-norm
    wrenches that balance the base rows. ``mass_factor`` (scalar or one per body) scales the
    bodies' inertial parameters in the world that makes the torques (the fitted model keeps
    the URDF's)."""
    model = pin.Model(robot.model)
    factors = np.broadcast_to(np.asarray(mass_factor, dtype=float), (model.njoints - 1,))
    for body in range(1, model.njoints):
        model.inertias[body] = pin.Inertia.FromDynamicParameters(
            factors[body - 1] * model.inertias[body].toDynamicParameters())
    data = model.createData()
    t = np.arange(0.0, duration, 1.0 / rate)
    q, dq, ddq = motion(robot, t, seed, still)
    n = len(t)
    Q = np.zeros((n, model.nq))
    V = np.zeros((n, model.nv))
    A = np.zeros((n, model.nv))
    Q[:, 2], Q[:, 6], Q[:, 7:], V[:, 6:], A[:, 6:] = 0.8, 1.0, q, dq, ddq
    if support == "feet":
        w = 2 * np.pi * 0.3
        roll = 0.05 * np.sin(w * t)
        Q[:, 3], Q[:, 6] = np.sin(roll / 2), np.cos(roll / 2)
        V[:, 3], A[:, 3] = 0.05 * w * np.cos(w * t), -w * w * roll
    tau = np.empty((n, robot.nv - 6))
    for k in range(n):
        r = pin.rnea(model, data, Q[k], V[k], A[k])
        if support == "feet":
            pin.computeJointJacobians(model, data, Q[k])
            pin.updateFramePlacements(model, data)
            J = np.concatenate([pin.getFrameJacobian(model, data, f, pin.ReferenceFrame.LOCAL)
                                for f in robot.contact_frame_ids])
            wrench = np.linalg.lstsq(J[:, :6].T, r[:6], rcond=None)[0]
            r = r - J.T @ wrench
        tau[k] = r[6:]
    offset, coulomb, viscous, scale = truth.T
    rng = np.random.default_rng(seed + 1)
    tau_m = (tau + offset + coulomb * sign_smooth(dq, SIGN_VELOCITY) + viscous * dq) / scale
    tau_m = tau_m + noise * rng.standard_normal(tau_m.shape)
    return JointSeries(t, Q, V, A, tau_m, support, None)


def relative(fit_values: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.abs(fit_values / truth - 1.0)


def in_drive_units(cal: JointCalibration, truth: np.ndarray, parameter: int) -> np.ndarray:
    """The truth of a friction parameter as the fit sees it: × fitted scale / true scale
    (where the scale is not identified it keeps its prior, and friction comes out in the
    drive's units, ``c / s``)."""
    return truth[:, parameter] * cal.scale / truth[:, SCALE]


def test_weld_known_answer(stock):
    """Every joint of a hanging robot: offsets within 0.03 N·m, Coulomb 3 %, viscous 10 %
    (20 % where the scale is not identified: friction then comes in the drive's units and
    the model torque's share ``RNEA (1/s − 1)`` leaks into it), scale 3 % where identified
    (the wrists' too: plain least squares on the noisy measured torque would shrink it by
    ~10 %), 1σ honest (≥ 80 % within 3σ)."""
    truth = draw_truth(stock, 0)
    fit = fit_joints(stock, synthetic_series(stock, truth), JointIdentifyParams(support="weld"))
    cal = fit.calibration
    ident = cal.identifiable
    assert ident[:, [OFFSET, COULOMB, VISCOUS]].all(), fit.reasons
    assert ident[:, SCALE].sum() >= 25, fit.reasons
    assert np.max(np.abs(cal.offset_nm - in_drive_units(cal, truth, OFFSET))) < 0.03
    assert np.max(relative(cal.coulomb_nm, in_drive_units(cal, truth, COULOMB))) < 0.03
    viscous = relative(cal.viscous_nms, in_drive_units(cal, truth, VISCOUS))
    assert np.max(viscous[ident[:, SCALE]]) < 0.10 and np.max(viscous) < 0.20
    assert np.max(relative(cal.scale[ident[:, SCALE]], truth[ident[:, SCALE], SCALE])) < 0.03
    wrists = [i for i, j in enumerate(cal.joints) if "wrist" in j and ident[i, SCALE]]
    assert len(wrists) >= 4
    seen = np.column_stack([in_drive_units(cal, truth, k) for k in (OFFSET, COULOMB, VISCOUS)]
                           + [truth[:, SCALE]])
    z = np.abs(cal.values - seen) / np.maximum(cal.std, 1e-12)
    assert np.mean(z[ident] < 3) > 0.8
    # an unidentified scale keeps its prior, its 1σ the prior's
    for i in np.flatnonzero(~ident[:, SCALE]):
        assert cal.scale[i] == 1.0 and cal.std[i, SCALE] == 0.05
        assert "scale" in fit.reasons[cal.joints[i]]


def test_unexercised_joint_keeps_its_prior(stock):
    truth = draw_truth(stock, 1)
    still = ("left_elbow_joint", "waist_yaw_joint")
    fit = fit_joints(stock, synthetic_series(stock, truth, duration=20.0, seed=1, still=still),
                     JointIdentifyParams(support="weld"))
    cal = fit.calibration
    prior = JointCalibration.prior(stock)
    for name in still:
        i = cal.joints.index(name)
        assert not cal.identifiable[i, COULOMB] and not cal.identifiable[i, VISCOUS]
        assert cal.values[i, COULOMB] == prior.values[i, COULOMB]
        assert cal.values[i, VISCOUS] == prior.values[i, VISCOUS]
        assert "not exercised" in fit.reasons[name]["coulomb"]
    moving = cal.joints.index("right_elbow_joint")
    assert cal.identifiable[moving, COULOMB] and cal.identifiable[moving, VISCOUS]


def test_standing_fits_the_rows_the_feet_do_not_reach(stock):
    """Standing, the feet's unknown wrenches reach the base and leg rows: the legs keep their
    prior, the waist and arms are recovered as when hanging."""
    rows = free_rows(stock, "feet")
    names = [stock.joint_names[r - 6] for r in rows]
    assert len(names) == 17 and not any(("hip" in n or "knee" in n or "ankle" in n) for n in names)
    truth = draw_truth(stock, 2)
    fit = fit_joints(stock, synthetic_series(stock, truth, "feet", duration=20.0, seed=2),
                     JointIdentifyParams(support="feet"))
    cal = fit.calibration
    for i, name in enumerate(cal.joints):
        if name in names:
            assert cal.identifiable[i, [OFFSET, COULOMB, VISCOUS]].all(), (name, fit.reasons.get(name))
            assert relative(cal.values[i, COULOMB], in_drive_units(cal, truth, COULOMB)[i]) < 0.03
            assert relative(cal.values[i, VISCOUS], in_drive_units(cal, truth, VISCOUS)[i]) < 0.10
        else:
            assert not cal.identifiable[i].any()
            assert "reach" in fit.reasons[name]["coulomb"]


def test_scale_is_confounded_with_mass(stock):
    """A world 5 % heavier than the URDF in every body is exactly a scale 1/1.05 on every joint
    (RNEA is linear in the inertial parameters, the supports' wrenches are unknown): the fit,
    trusting the model, moves every identified scale by −4.8 %, and the friction with it (the
    fit measures friction in the model's units: ``c / 1.05``)."""
    truth = draw_truth(stock, 3)
    series = synthetic_series(stock, truth, duration=20.0, seed=3, mass_factor=1.05)
    fit = fit_joints(stock, series, JointIdentifyParams(support="weld", max_samples=1500))
    cal = fit.calibration
    ok = cal.identifiable[:, SCALE]
    assert ok.sum() >= 20
    shift = cal.scale[ok] / truth[ok, SCALE] - 1.0
    assert np.median(shift) == pytest.approx(1 / 1.05 - 1, abs=0.003)
    assert np.max(np.abs(shift - (1 / 1.05 - 1))) < 0.03
    assert np.median(relative(cal.coulomb_nm, truth[:, COULOMB] / 1.05)) < 0.01


def weld_frame(robot: RobotModel, truth: np.ndarray, *, duration: float = 20.0, rate: float = 500.0,
               seed: int = 0, gap: tuple[float, float] | None = (9.0, 9.3)) -> pd.DataFrame:
    """A dataset table of a hanging robot (IMU still and upright) whose joints move and whose
    measured torques follow ``truth``; ``gap``: a stretch [s] of samples left out."""
    series = synthetic_series(robot, truth, duration=duration, rate=rate, seed=seed)
    n = len(series.t)
    frame = {"t": series.t, schema.STAMP: (series.t * 1e9).astype(np.int64)}
    for kind, values in (("q", series.q[:, 7:]), ("dq", series.v[:, 6:]), ("tau", series.tau_m)):
        for column, x in zip(schema.joint_columns(kind, robot.joint_names), values.T, strict=True):
            frame[column] = x
    R_base_imu = np.asarray(robot.model.frames[robot.imu_frame_id].placement.rotation)
    quat = pin.Quaternion(R_base_imu)
    imu = dict(zip(schema.IMU_COLUMNS, (*(R_base_imu.T @ np.array([0.0, 0.0, 9.81])), 0.0, 0.0, 0.0,
                                        quat.w, quat.x, quat.y, quat.z), strict=True))
    frame.update({column: np.full(n, value) for column, value in imu.items()})
    table = pd.DataFrame(frame)
    if gap is not None:
        table = table[(table["t"] < gap[0]) | (table["t"] > gap[1])].reset_index(drop=True)
    return table


def write_weld_dataset(directory: Path, robot: RobotModel, truth: np.ndarray, **kwargs) -> Path:
    path = syn.write_dataset(directory, weld_frame(robot, truth, **kwargs), robot)
    meta = json.loads((path / schema.META_FILE).read_text())
    joints = {name: {"coulomb_nm": truth[i, COULOMB], "viscous_nms": truth[i, VISCOUS],
                     "scale": truth[i, SCALE], "offset_nm": truth[i, OFFSET]}
              for i, name in enumerate(robot.joint_names)}
    meta["truth_joints"] = {"joints": joints, "base": "welded"}
    (path / schema.META_FILE).write_text(json.dumps(meta))
    return path


def test_dataset_path_filters_both_sides_and_cuts_at_gaps(stock, tmp_path):
    """Through a dataset: the accelerations are the accel stage's Savitzky–Golay derivative
    (which carries its kernel K; the measured side gets K too), the log has a gap (two
    segments), the support is read from meta.json, and the errors against the truth
    come back."""
    truth = draw_truth(stock, 4)
    path = write_weld_dataset(tmp_path / "ds", stock, truth, seed=4)
    result = identify_joints_dataset(path)
    fit = result.fit
    assert fit.support == "weld" and fit.calibration.meta["segments"] == 2
    cal = fit.calibration
    assert cal.identifiable[:, [OFFSET, COULOMB, VISCOUS]].all(), fit.reasons
    assert np.max(relative(cal.coulomb_nm, in_drive_units(cal, truth, COULOMB))) < 0.03
    ok = cal.identifiable[:, SCALE]
    viscous = relative(cal.viscous_nms, in_drive_units(cal, truth, VISCOUS))
    assert np.max(viscous[ok]) < 0.10 and np.max(viscous) < 0.20
    assert np.max(relative(cal.scale[ok], truth[ok, SCALE])) < 0.03
    assert set(result.errors) == set(stock.joint_names)
    knee = stock.joint_names.index("left_knee_joint")
    assert result.errors["left_knee_joint"]["coulomb"] == pytest.approx(
        cal.coulomb_nm[knee] / truth[knee, COULOMB] - 1)


# --------------------------------------------------------------------------- simulator
def simulated(directory: Path, scenario: str, duration: float | None, seed: int = 0) -> Path:
    """``vskin simulate SCENARIO --robot g1-stock`` then ``vskin convert``: the dataset folder."""
    vskin = [sys.executable, "-m", "virtualskin"]
    log = directory / f"{scenario}.mcap"
    extra = ["--duration", str(duration)] if duration else []
    subprocess.run([*vskin, "simulate", scenario, "--robot", "g1-stock", "--seed", str(seed), *extra,
                    "-o", str(log)], check=True, capture_output=True)
    subprocess.run([*vskin, "convert", str(log), "--robot", "g1-stock", "-o", str(directory / scenario)],
                   check=True, capture_output=True)
    return directory / scenario


def bars(result, joints: list[str]) -> dict[str, list[str]]:
    """The joints that miss the issue's bars: Coulomb / viscous beyond 15 % on exercised
    (identified) joints, scale beyond 3 % where identified."""
    cal, truth = result.fit.calibration, result.truth
    missed: dict[str, list[str]] = {"coulomb": [], "viscous": [], "scale": []}
    for name in joints:
        i = cal.joints.index(name)
        for parameter, key, bar in (("coulomb", "coulomb_nm", 0.15), ("viscous", "viscous_nms", 0.15),
                                    ("scale", "scale", 0.03)):
            k = PARAMETERS.index(parameter)
            if cal.identifiable[i, k] and abs(cal.values[i, k] / truth[name][key] - 1) > bar:
                missed[parameter].append(name)
    return missed


@pytest.fixture(scope="module")
def short_hanging(tmp_path_factory) -> Path:
    return simulated(tmp_path_factory.mktemp("hang"), "calibrate-hanging", 10.0)


def test_simulated_hanging_short(short_hanging, stock):
    """CI form: one 10 s pass of ``calibrate-hanging`` (realistic g1-stock motor model):
    the support is read from the log, Coulomb within 15 % and the scale within 3 % on every
    joint the fit identifies, every leg joint's friction identified."""
    result = identify_joints_dataset(short_hanging)
    assert result.fit.support == "weld" and result.truth is not None
    cal = result.fit.calibration
    legs = [i for i, j in enumerate(cal.joints) if any(p in j for p in ("hip", "knee", "ankle"))]
    assert cal.identifiable[legs][:, [COULOMB, VISCOUS]].all(), result.fit.reasons
    missed = bars(result, list(cal.joints))
    assert not missed["coulomb"] and not missed["scale"], missed


@pytest.mark.slow
def test_simulated_calibration_full_length(tmp_path, stock):
    """Full length (34 s each) ``calibrate-hanging`` and ``calibrate`` on g1-stock: Coulomb
    within 15 % and scale within 3 % on every identified joint; viscous within 15 % on at
    least 80 % of them (hanging: all joints; standing: the arms, the waist's rows carrying
    the base acceleration's errors, docs/identify.md; the rest: see
    ``test_simulated_viscous_all_joints``)."""
    for scenario in ("calibrate-hanging", "calibrate"):
        result = identify_joints_dataset(simulated(tmp_path, scenario, None))
        cal = result.fit.calibration
        missed = bars(result, list(cal.joints))
        assert not missed["coulomb"] and not missed["scale"], (scenario, missed)
        judged = [j for i, j in enumerate(cal.joints) if cal.identifiable[i, VISCOUS]
                  and (scenario == "calibrate-hanging" or "waist" not in j)]
        assert len(set(missed["viscous"]) & set(judged)) <= 0.2 * len(judged), (scenario, missed)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the simulator logs q, dq one physics step (1 ms) after the "
                                       "torque it reports: gravity stiffness × 1 ms reads as negative "
                                       "viscous friction (hip pitch −14 %, waist roll −16 to −40 %)")
def test_simulated_viscous_all_joints(tmp_path, stock):
    result = identify_joints_dataset(simulated(tmp_path, "calibrate-hanging", None))
    assert not bars(result, list(result.fit.calibration.joints))["viscous"]
