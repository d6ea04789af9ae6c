"""Observability: the split of the G1's links with and without foot F/T, against brute force."""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest

from virtualskin.errors import PipelineError
from virtualskin.pipeline.stages import observability as ob

LEGS = tuple(f"{side}_{part}_link" for side in ("left", "right")
             for part in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch"))


@pytest.fixture(scope="module")
def stock():
    from virtualskin.models.robot import RobotModel

    return RobotModel.load("g1-stock")


@pytest.fixture(scope="module")
def double(stock):
    return ob.analyse(stock, "both")


def test_double_support_without_ft_hides_the_legs(stock, double):
    observable = double.observable()
    assert len(double.links) == 28
    assert {link for link, yes in observable.items() if not yes} == set(LEGS)
    assert sum(observable.values()) == 18
    assert double.unknown == ("left_foot", "right_foot")
    # a leg contact is explained by the pelvis, by every leg link between it and the pelvis
    # and by the other leg's hip-pitch link (collinear axes); not by more distal links
    for side, other in (("left", "right"), ("right", "left")):
        chain = [f"{side}_{part}_link" for part in ("hip_pitch", "hip_roll", "hip_yaw", "knee",
                                                    "ankle_pitch")]
        for d, link in enumerate(chain):
            by = set(double.explained_by(link))
            assert {"pelvis", f"{other}_hip_pitch_link", *chain[:d]} <= by, (link, by)
            assert not by & set(chain[d + 1:]), (link, by)
            assert ob.NO_CONTACT not in by
    # the pelvis is observable, but explains every leg contact: the trap
    assert set(double.explained("pelvis")) == set(LEGS)
    assert set(double.confusable()["pelvis"]) == set(LEGS)
    # exact confusions are at rounding level, real separations orders of magnitude above
    explained = double.residual_wrench[double.explains]
    separated = double.residual_wrench[~double.explains]
    assert explained.max() < 1e-10 and separated.min() > 1e-3
    # "no contact" leaves 0.2-8 N·m of a 20 N leg push; a pelvis point force 0.004-1 N·m
    legs = [double.links.index(link) for link in LEGS]
    assert 0.1 < double.residual_wrench[-1, legs].min() and double.residual_wrench[-1, legs].max() < 10
    pelvis_point = double.residual_point[double.links.index("pelvis"), legs]
    assert 1e-3 < pelvis_point.min() and pelvis_point.max() < 1.5
    # the point-force model confuses only leg links with leg links (knee and ankle pitch
    # pushes, 2 and 1 identifiable directions, match a point force on the hip yaw link)
    point = double.explains_point & ~np.eye(len(double.links), dtype=bool)
    assert not point[:, [double.links.index(k) for k in double.links if k not in LEGS]].any()
    assert point[double.links.index("left_hip_yaw_link"), double.links.index("left_knee_link")]
    assert all(double.links[h] in LEGS for h, _ in zip(*np.nonzero(point), strict=True))
    # leg forces are not determined; the upper body's are, 5-30 N per N·m
    condition = dict(zip(double.links, double.condition, strict=True))
    assert all(np.isinf(condition[link]) for link in LEGS)
    assert all(3 < condition[link] < 30 for link in double.links if link not in LEGS)


@pytest.mark.parametrize("side", ["left", "right"])
def test_a_lifted_foot_makes_its_leg_observable(stock, side):
    other = "right" if side == "left" else "left"
    result = ob.analyse(stock, side, point=False)
    assert result.stance == (f"{side}_foot",)
    hidden = {link for link, yes in result.observable().items() if not yes}
    assert hidden == {link for link in LEGS if link.startswith(side)}
    assert all(result.observable()[link] for link in LEGS if link.startswith(other))


def test_with_ft_every_link_is_observable(g1):
    result = ob.analyse(g1, "both")
    assert result.unknown == ()
    assert all(result.observable().values()) and len(result.links) == 28
    assert not any(result.confusable().values())
    assert np.all(np.isfinite(result.condition)) and result.condition.max() < 2.0


def _independent_columns(robot, q, link, feet):
    """``J_linkᵀ`` (nv, 6) at the link frame (LOCAL_WORLD_ALIGNED) and the feet's ``J_footᵀ``,
    straight from Pinocchio's frame Jacobians (not the module's masking of ``data.J``)."""
    model = robot.model
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    J_link = pin.getFrameJacobian(model, data, robot.link(link).frame_id, aligned)
    U = [pin.getFrameJacobian(model, data, robot.frame_id(c.frame), pin.ReferenceFrame.LOCAL)
         for c in robot.config.contacts if c.name in feet]
    return J_link.T, (np.concatenate(U, axis=0).T if U else np.zeros((robot.nv, 0)))


@pytest.mark.parametrize(("h", "k", "explains"), [
    ("pelvis", "left_knee_link", True),
    ("right_hip_pitch_link", "left_hip_yaw_link", True),
    ("left_knee_link", "left_hip_roll_link", False),
    ("left_hip_pitch_link", "pelvis", False),
    ("torso_link", "waist_roll_link", False),
])
def test_rank_test_against_brute_force_least_squares(stock, double, h, k, explains):
    """Random wrenches on k, fitted by lstsq with h's wrench and both feet's: the residual is
    ~0 exactly when the rank test says h explains k, at every pose."""
    rng = np.random.default_rng(3)
    poses = ob.observability_poses(stock)
    worst = 0.0
    for q in poses:
        A_k, U = _independent_columns(stock, q, k, ("left_foot", "right_foot"))
        A_h, _ = _independent_columns(stock, q, h, ())
        wrenches = rng.normal(size=(6, 200)) * np.array([20, 20, 20, 2, 2, 2])[:, None]
        pushes = A_k @ wrenches
        basis = np.concatenate([A_h, U], axis=1)
        fit, *_ = np.linalg.lstsq(basis, pushes, rcond=None)
        worst = max(worst, float(np.linalg.norm(pushes - basis @ fit, axis=0).max()))
    assert (worst < 1e-8) == explains, worst
    assert double.explains[double.links.index(h), double.links.index(k)] == explains


def test_push_residual_matches_brute_force(stock):
    """The module's push residual for one pair equals lstsq on independently built columns."""
    q = ob.observability_poses(stock, 1)
    links = ("pelvis", "left_elbow_link")
    columns = ob.pose_columns(stock, q, links, ("left_foot", "right_foot"), samples=6)[0]
    residual = ob.wrench_residuals(columns)
    model, data = stock.model, stock.model.createData()
    pin.forwardKinematics(model, data, q[0])
    elbow = stock.link("left_elbow_link")
    T_world_elbow = data.oMi[elbow.joint_id]
    A_pelvis, U = _independent_columns(stock, q[0], "pelvis", ("left_foot", "right_foot"))
    points, inward = ob._surface_samples(stock, ("left_elbow_link",), 6)
    for s in range(6):
        point_world = T_world_elbow.act(points[0, s])
        force = ob.PUSH_N * (T_world_elbow.rotation @ inward[0, s])
        # generalized force of a point force: J_Pᵀ f with J_P the point's world-aligned Jacobian
        frame = pin.Frame("probe", elbow.joint_id, 0, pin.SE3(np.eye(3), points[0, s]),
                          pin.FrameType.OP_FRAME)
        probe_model = pin.Model(model)
        fid = probe_model.addFrame(frame)
        model_data = probe_model.createData()
        pin.computeJointJacobians(probe_model, model_data, q[0])
        pin.updateFramePlacements(probe_model, model_data)
        assert np.allclose(model_data.oMf[fid].translation, point_world, atol=1e-12)
        J = pin.getFrameJacobian(probe_model, model_data, fid,
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        push = J.T @ force
        assert np.allclose(push, columns.push[1, s], atol=1e-9)
        basis = np.concatenate([A_pelvis, U], axis=1)
        fit, *_ = np.linalg.lstsq(basis, push, rcond=None)
        assert abs(np.linalg.norm(push - basis @ fit) - residual[0, 1, s]) < 1e-9
        fit, *_ = np.linalg.lstsq(U, push, rcond=None)
        assert abs(np.linalg.norm(push - U @ fit) - residual[2, 1, s]) < 1e-9


def test_condition_is_the_force_spread_of_a_noisy_fit(stock):
    """Monte Carlo: the fitted force of a torso wrench under unit row noise spreads by
    ``condition`` (√tr of the force covariance), with and without the feet unknown."""
    rng = np.random.default_rng(7)
    q = ob.observability_poses(stock, 1)
    for feet in ((), ("left_foot", "right_foot")):
        columns = ob.pose_columns(stock, q, ("torso_link",), feet, samples=1)[0]
        expected = ob.force_condition(columns)[0]
        A = np.concatenate([columns.unknown, columns.wrench[0]], axis=1)
        truth = np.concatenate([rng.normal(size=A.shape[1] - 6), [5, 0, -3, 0.5, 0, 0]])
        noisy = (A @ truth)[:, None] + rng.normal(size=(stock.nv, 4000))
        fit, *_ = np.linalg.lstsq(A, noisy, rcond=None)
        force = fit[-6:-3] - truth[-6:-3, None]
        measured = float(np.sqrt(np.mean(np.sum(force**2, axis=0))))
        assert abs(measured / expected - 1) < 0.05, (feet, measured, expected)


def test_conditioning_table(stock):
    rows = ob.conditioning_table(stock, (0.1, 0.5, 1.0))
    assert [r.label for r in rows] == list(ob.TABLE_LINKS)
    for row in rows:
        assert np.allclose(np.array(row.with_ft) / np.array(row.sigmas_nm), row.with_ft[-1])
        # with F/T the base force rows give the force: √3 σ at most
        assert 0.9 * np.sqrt(3) < row.with_ft[-1] <= np.sqrt(3) + 1e-9
        # without, 5-15 times worse on the G1
        assert 5 < row.without_ft[-1] / row.with_ft[-1] < 15, row


def test_confusable_is_fast_and_deterministic(stock):
    q = ob.observability_poses(stock, 5)
    start = time.perf_counter()
    first = ob.confusable(stock, "left_foot+right_foot", q)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, elapsed
    assert first == ob.confusable(stock, "both", q)
    assert set(first["pelvis"]) == set(LEGS)
    assert first["torso_link"] == ()
    assert "pelvis" in first["left_knee_link"]
    observable = ob.observable(stock, ("left_foot",), q[:2])
    assert not observable["left_knee_link"] and observable["right_knee_link"]
    np.testing.assert_array_equal(ob.observability_poses(stock), ob.observability_poses(stock))


def test_stance_words(stock):
    assert ob.stance_contacts(stock, "both") == ("left_foot", "right_foot")
    assert ob.stance_contacts(stock, "right_foot+left_foot") == ("left_foot", "right_foot")
    assert ob.stance_contacts(stock, "left") == ("left_foot",)
    assert ob.stance_contacts(stock, "") == ()
    assert ob.stance_contacts(stock, "none") == ()
    with pytest.raises(PipelineError, match=r"middle.*both.*left.*right_foot"):
        ob.stance_contacts(stock, "middle")
    with pytest.raises(PipelineError, match="not searched"):
        ob.analyse(stock, "both", links=("left_ankle_roll_link",))
