"""The wrench stage's compiled residual, written over the RNEA's output, against its numpy form
and against the form with copied F/T Jacobians."""
from __future__ import annotations

import numpy as np

from tests.pipeline import mujoco_truth as mt
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import wrench as wr
from virtualskin.pipeline.stages.state import StateParams, run_state


def _inputs(robot, seed: int):
    """The residual's inputs on the cached MuJoCo trajectory: signals, state, frame terms and
    a random acceleration (N, nv)."""
    signals = mt.signals_of(mt.cached_trajectory(robot))
    state = run_state(robot, signals, StateParams())
    terms = dyn.StateTerms(dyn.estimator_model(robot), state.q, state.v)
    return signals, state, terms, np.random.default_rng(seed).normal(size=state.v.shape)


def test_residual_equals_the_copied_jacobians_form(g1):
    signals, state, terms, a = _inputs(g1, 9)
    frames = terms.frames()
    copied = frames.jacobian[:, frames.index(g1.ft_frame_ids)]
    reference = (dyn.rnea(terms.est, state.q, state.v, a)
                 - dyn.joint_torques_full(signals.tau_joints)
                 - dyn.jacobian_transpose_wrench(copied, signals.ft))
    np.testing.assert_allclose(wr.residual(g1, signals, state, a, terms), reference,
                               rtol=1e-12, atol=1e-9)  # the compiled pass
    np.testing.assert_array_equal(wr.residual_reference(g1, signals, state, a, terms),
                                  reference)
    assert np.shares_memory(wr.frame_jacobians(frames, g1.ft_frame_ids), frames.jacobian)


def test_residual_in_place_matches_the_reference_and_owns_its_array(g1):
    signals, state, terms, a = _inputs(g1, 21)
    inputs = (signals.tau_joints.copy(), signals.ft.copy(), a.copy())
    got = wr.residual(g1, signals, state, a, terms)
    want = wr.residual_reference(g1, signals, state, a, terms)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    frames = terms.frames()
    for array in (signals.tau_joints, signals.ft, a, state.q, state.v, frames.jacobian):
        assert not np.shares_memory(got, array)
    for before, after in zip(inputs, (signals.tau_joints, signals.ft, a), strict=True):
        assert np.array_equal(before, after)  # the inputs are left as they were
    # the stage's noise band without foot unknowns: zeros of δE's shape
    out = wr.run_wrench(g1, signals, state, None, wr.WrenchParams(), terms)
    assert out.noise_band.shape == out.delta_E.shape and not out.noise_band.any()
