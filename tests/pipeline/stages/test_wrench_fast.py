"""The wrench stage's compiled residual, written over the RNEA's output, against its numpy form."""
from __future__ import annotations

import numpy as np

from tests.pipeline import mujoco_truth as mt
from virtualskin.pipeline import dynamics as dyn
from virtualskin.pipeline.stages import wrench as wr
from virtualskin.pipeline.stages.state import StateParams, run_state


def test_residual_in_place_matches_the_reference_and_owns_its_array(g1):
    trajectory = mt.cached_trajectory(g1)
    signals = mt.signals_of(trajectory)
    state = run_state(g1, signals, StateParams())
    terms = dyn.StateTerms(dyn.estimator_model(g1), state.q, state.v)
    a = np.random.default_rng(21).normal(size=state.v.shape)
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
