"""The compiled dynamics kernels (virtualskin._kernels) against Pinocchio's own Python loop."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import symmetrized_from_upper
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline import kernels

FIELDS = ("jacobian", "drift", "R_world_frame", "p_world_frame", "mass_matrix", "J_world")


def _states(model: pin.Model, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random configurations (joints within their limits, base within 2 m) and velocities."""
    rng = np.random.default_rng(seed)
    np.random.seed(seed)  # pin.randomConfiguration draws from numpy's global generator  # noqa: NPY002
    lower = np.maximum(model.lowerPositionLimit, -2.0)
    upper = np.minimum(model.upperPositionLimit, 2.0)
    q = np.stack([pin.randomConfiguration(model, lower, upper) for _ in range(n)])
    return q, rng.normal(scale=2.0, size=(n, model.nv))


def test_the_compiled_kernels_are_installed():
    # the extension is built at install (scikit-build-core): a missing one is a broken install,
    # not a slower fallback
    assert kernels.AVAILABLE


@pytest.mark.parametrize("name", ["g1", "talos"])
def test_frame_terms_match_pinocchios_python_loop(robots, name):
    robot = robots[name]
    est = dyn.estimator_model(robot)
    q, v = _states(est.model, 40, seed=7)
    frames = (*dyn.stage_frames(robot, est), robot.imu_frame_id, est.model.nframes - 1)
    reference = dyn.frame_terms_reference(est, q, v, frames, with_mass=True)
    compiled = kernels.frame_terms(est, q, v, frames, with_mass=True, threads=1)
    assert compiled.frame_ids == reference.frame_ids
    for field in FIELDS:
        want, got = getattr(reference, field), getattr(compiled, field)
        assert got.shape == want.shape, field
        scale = max(1.0, float(np.max(np.abs(want))))
        assert np.max(np.abs(got - want)) <= 1e-9 * scale, field
    # the same Pinocchio operations (the forward kinematics joint by joint, second order only
    # on the frames' chains; the LOCAL Jacobian written in place): the same bits
    for field in FIELDS:
        assert np.array_equal(getattr(reference, field), getattr(compiled, field)), field
    # mirrored in C++: exactly what the one symmetrization makes of it (DESIGN), bit for bit
    assert np.array_equal(compiled.mass_matrix, np.swapaxes(compiled.mass_matrix, 1, 2))
    assert np.array_equal(symmetrized_from_upper(compiled.mass_matrix), compiled.mass_matrix)
    # and the dispatch of dynamics.frame_terms takes the compiled path
    dispatched = dyn.frame_terms(est, q, v, frames)
    assert dispatched.mass_matrix is None
    assert np.array_equal(dispatched.jacobian, compiled.jacobian)


@pytest.mark.parametrize("name", ["g1", "talos"])
def test_frame_terms_keep_the_joint_poses_of_joint_poses(robots, name):
    # the searched links' joints from the frame-terms pass: joint_poses' bits (one forward
    # kinematics less), in the compiled kernel and in the reference loop alike
    robot = robots[name]
    est = dyn.estimator_model(robot)
    q, v = _states(est.model, 23, seed=17)
    frames = dyn.stage_frames(robot, est)
    joints = (est.model.njoints - 1, 1, 3, 3)  # any order, a repeat
    R, p = kernels.joint_poses(est, q, joints, threads=1)
    compiled = kernels.frame_terms(est, q, v, frames, joint_ids=joints, threads=2)
    reference = dyn.frame_terms_reference(est, q, v, frames, joint_ids=joints)
    for terms in (compiled, reference):
        assert terms.joint_ids == joints
        assert np.array_equal(terms.R_world_joint, R)
        assert np.array_equal(terms.p_world_joint, p)
    # the frame Jacobians written straight into the output: getFrameJacobian's bits
    for field in FIELDS[:4]:
        assert np.array_equal(getattr(compiled, field), getattr(reference, field)), field
    plain = kernels.frame_terms(est, q, v, frames)
    assert plain.joint_ids == () and plain.R_world_joint is None
    assert np.array_equal(plain.jacobian, compiled.jacobian)
    with pytest.raises(PipelineError, match="joint id 999"):
        kernels.frame_terms(est, q, v, frames, joint_ids=(1, 999))


def test_state_terms_hand_out_the_searched_links_poses(robots):
    robot = robots["g1"]
    est = dyn.estimator_model(robot)
    q, v = _states(est.model, 9, seed=19)
    joints = tuple(robot.link(name).joint_id for name in robot.search_links)
    R, p = kernels.joint_poses(est, q, joints, threads=1)
    shared = dyn.StateTerms(est, q, v)
    assert shared.joint_ids == joints
    before = shared.joint_poses(joints)  # no frame terms yet: the kernel of its own
    terms = shared.frames()
    after = shared.joint_poses(joints)
    assert after[0] is terms.R_world_joint and after[1] is terms.p_world_joint
    other = shared.joint_poses(joints[:3])  # other links: the kernel of its own
    for (R_got, p_got), sub in ((before, slice(None)), (after, slice(None)), (other, slice(0, 3))):
        assert np.array_equal(R_got, R[:, sub]) and np.array_equal(p_got, p[:, sub])


def test_threads_give_the_same_bits(robots):
    robot = robots["g1"]
    est = dyn.estimator_model(robot)
    # not a multiple of the threads, nor of the blocks (8 samples) the workers take in turn
    q, v = _states(est.model, 33, seed=3)
    frames = dyn.stage_frames(robot, est)
    joints = (1, 5, 12)
    one = kernels.frame_terms(est, q, v, frames, joint_ids=joints, with_mass=True, threads=1)
    for threads in (2, 5, 64):  # more threads than samples too
        many = kernels.frame_terms(est, q, v, frames, joint_ids=joints, with_mass=True,
                                   threads=threads)
        for field in (*FIELDS, "R_world_joint", "p_world_joint"):
            assert np.array_equal(getattr(one, field), getattr(many, field)), (threads, field)
    assert np.array_equal(kernels.joint_jacobians(est, q, threads=1),
                          kernels.joint_jacobians(est, q, threads=2))


@pytest.mark.parametrize("name", ["g1", "talos"])
def test_rnea_gives_the_bits_of_pinocchios_rnea_in_parallel(robots, name):
    robot = robots[name]
    est = dyn.estimator_model(robot, threads=2)
    q, v = _states(est.model, 37, seed=13)
    a = np.random.default_rng(14).normal(scale=5.0, size=v.shape)
    want = dyn.rnea_reference(est, q, v, a)
    assert np.max(np.abs(want)) > 1.0  # not a trivial case
    for threads in (1, 2, 64):
        assert np.array_equal(kernels.rnea(est, q, v, a, threads=threads), want), threads
    assert np.array_equal(dyn.rnea(est, q, v, a), want)  # the dispatch
    with pytest.raises(PipelineError, match="samples"):
        kernels.rnea(est, q, v, a[:-1])


@pytest.mark.parametrize("name", ["g1", "icub"])
def test_joint_jacobians_and_placements_match_pinocchio(robots, name):
    robot = robots[name]
    q, _ = _states(robot.model, 25, seed=11)
    want = dyn.joint_jacobians_reference(robot.model, q)
    assert np.max(np.abs(kernels.joint_jacobians(robot.model, q, threads=2) - want)) <= 1e-9
    assert np.array_equal(dyn.joint_jacobians(robot.model, q), kernels.joint_jacobians(robot.model, q))
    T = kernels.placements(robot.model, q, threads=2)
    assert T.shape == (len(q), robot.model.njoints, 4, 4)
    data = robot.model.createData()
    for k in (0, 12, 24):
        pin.forwardKinematics(robot.model, data, q[k])
        for j in range(robot.model.njoints):
            assert np.max(np.abs(T[k, j] - data.oMi[j].homogeneous)) <= 1e-12
    joints = [robot.model.njoints - 1, 1, 3]  # any order, a subset
    R, p = kernels.joint_poses(robot.model, q, joints, threads=2)
    assert np.array_equal(R, T[:, joints][..., 0:3, 0:3])
    assert np.array_equal(p, T[:, joints][..., 0:3, 3])


def test_the_kernel_copies_the_estimator_models_inertias(robots):
    # the estimator model removes the feet's inertia: the compiled copy must hold the edited
    # model, not the robot's (crba sees the difference; the kinematics do not)
    robot = robots["g1"]
    est = dyn.estimator_model(robot)
    q, v = _states(est.model, 3, seed=5)
    frames = dyn.stage_frames(robot, est)
    ours = kernels.frame_terms(est, q, v, frames, with_mass=True).mass_matrix
    full = kernels.frame_terms(kernels.KernelModel.of(robot.model), q, v, frames,
                               with_mass=True).mass_matrix
    assert ours is not None and full is not None
    assert np.max(np.abs(ours - full)) > 1e-3
    assert est.kernel is est.kernel  # serialized once per estimator model


def test_bad_arguments_are_pipeline_errors(robots):
    robot = robots["g1"]
    est = dyn.estimator_model(robot)
    q, v = _states(est.model, 2, seed=1)
    with pytest.raises(PipelineError, match="frame id 100000"):
        kernels.frame_terms(est, q, v, (100000,))
    with pytest.raises(PipelineError, match="threads must be ≥ 1"):
        kernels.frame_terms(est, q, v, (1,), threads=0)
    with pytest.raises(PipelineError, match=r"expected \(N, "):
        kernels.joint_jacobians(est, q[:, :-1])
    with pytest.raises(PipelineError, match="samples"):
        kernels.frame_terms(est, q, v[:1], (1,))
    with pytest.raises(PipelineError, match="joint id 999"):
        kernels.joint_poses(est, q, [1, 999])


def test_batch_workers_divide_the_cpus_between_them():
    from virtualskin.pipeline.batch import plan_threads

    assert plan_threads(None, None, logs=10, cpus=8) == (8, 1)
    assert plan_threads(None, None, logs=1, cpus=8) == (1, 8)  # one log: every CPU its own
    assert plan_threads(None, None, logs=3, cpus=8) == (3, 2)
    assert plan_threads(None, 2, logs=10, cpus=8) == (4, 2)
    assert plan_threads(None, 16, logs=10, cpus=8) == (1, 16)  # one worker, threads as asked
    assert plan_threads(2, None, logs=10, cpus=8) == (2, 4)
    assert plan_threads(3, 2, logs=10, cpus=8) == (3, 2)
    assert plan_threads(16, None, logs=10, cpus=8) == (10, 1)
    with pytest.raises(PipelineError, match="3 workers × 3 threads exceed the 8 CPUs"):
        plan_threads(3, 3, logs=10, cpus=8)
    with pytest.raises(PipelineError, match="threads must be at least 1"):
        plan_threads(None, 0, logs=10, cpus=8)


def test_threads_on_the_command_line(tmp_path):
    from tests.cli_helpers import one_error_line, run_cli
    from virtualskin.pipeline.batch import default_jobs

    log = tmp_path / "a.mcap"
    log.write_bytes(b"not read: the threads fail first")
    cpus = default_jobs()
    line = one_error_line(run_cli("batch", "run", log, "--robot", "g1", "-o", tmp_path / "out",
                                  "-j", cpus, "--threads", 2))
    assert f"exceed the {cpus} CPUs" in line
    assert not (tmp_path / "out").exists()
    assert "--threads" in one_error_line(run_cli("estimate", tmp_path, "--threads", "0"))
    assert "--threads N" in run_cli("estimate", "--help").output


def test_locate_takes_the_default_links_poses_from_the_frame_terms(robots):
    from virtualskin.pipeline.stages import locate

    robot = robots["g1"]
    est = dyn.estimator_model(robot)
    q, v = _states(est.model, 7, seed=23)
    links = tuple(robot.search_links)
    shared = dyn.StateTerms(est, q, v)
    terms = shared.frames()
    kin = locate.kinematics(robot, q, links, shared)
    assert kin.R_world_link is terms.R_world_joint and kin.p_world_link is terms.p_world_joint
    R, p = kernels.joint_poses(est, q, [robot.link(name).joint_id for name in links])
    assert np.array_equal(kin.R_world_link, R) and np.array_equal(kin.p_world_link, p)
    some = locate.kinematics(robot, q, links[2:5], shared)  # other links: joint_poses
    assert np.array_equal(some.R_world_link, R[:, 2:5])


def test_output_block_arrays_are_disjoint_contiguous_views_of_one_aligned_block():
    shapes = ((3, 2, 6, 5), (3, 2, 6), (0, 4), (7,), (2, 3, 3))
    arrays = kernels.output_block(*shapes)
    assert [a.shape for a in arrays] == list(shapes)
    base = arrays[0].base
    assert all(a.base is base and a.flags["C_CONTIGUOUS"] and a.dtype == np.float64
               for a in arrays)
    assert arrays[0].ctypes.data % kernels.HUGE_PAGE == 0
    assert all(a.ctypes.data % 64 == 0 for a in arrays if a.size)
    for k, a in enumerate(arrays):
        a[...] = k
    assert all(np.all(a == k) for k, a in enumerate(arrays))  # no overlap


def test_frame_terms_of_other_joint_types_run_pinocchios_whole_forward_kinematics():
    # the kernel runs the forward kinematics' steps itself for the free flyer and revolute
    # joints only; a spherical or prismatic joint takes Pinocchio's own call: same bits
    from types import SimpleNamespace

    rng = np.random.default_rng(29)
    model = pin.Model()
    parent = 0
    joints = (pin.JointModelFreeFlyer(), pin.JointModelSpherical(), pin.JointModelRY(),
              pin.JointModelPX(), pin.JointModelRevoluteUnaligned(0.6, 0.0, 0.8))
    for k, joint in enumerate(joints):
        parent = model.addJoint(parent, joint, pin.SE3.Random(), f"j{k}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
    frames = tuple(model.addFrame(pin.Frame(f"f{j}", j, pin.SE3.Random(), pin.FrameType.OP_FRAME))
                   for j in (2, model.njoints - 1))
    q = np.stack([pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
                  for _ in range(6)])
    v = rng.normal(size=(6, model.nv))
    reference = dyn.frame_terms_reference(SimpleNamespace(model=model), q, v, frames,  # type: ignore[arg-type]
                                          joint_ids=(1, 4), with_mass=True)
    compiled = kernels.frame_terms(kernels.KernelModel.of(model), q, v, frames, joint_ids=(1, 4),
                                   with_mass=True, threads=2)
    for field in (*FIELDS, "R_world_joint", "p_world_joint"):
        assert np.array_equal(getattr(reference, field), getattr(compiled, field)), field
