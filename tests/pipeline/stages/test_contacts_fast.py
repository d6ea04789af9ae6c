"""contacts' compiled single-fit χ² against its numpy reference (1e-12 relative; the rest exact)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from tests.pipeline.stages.test_contacts import _point_force, _surface_push
from virtualskin.data.sim.controller import stance_configuration
from virtualskin.models.robot import RobotModel
from virtualskin.pipeline.stages import locate as loc
from virtualskin.pipeline.stages.contacts import Contacts, ContactsParams, run_contacts
from virtualskin.pipeline.stages.noise import NoiseModel


def _same(fast: Contacts, reference: Contacts) -> None:
    """Every field equal; χ² within 1e-12 relative (the whitening's sums run in another
    order than the BLAS product's), the same NaN."""
    for name in fast.__dataclass_fields__:
        a, b = getattr(fast, name), getattr(reference, name)
        if name == "chi2":
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=0.0)
        elif isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            assert a == b


def _samples(robot: RobotModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``q``, ``δE`` and the total force: single pushes and pairs (searched), noisy, and a
    sample with a non-finite row."""
    q = stance_configuration(robot)
    data = robot.model.createData()
    pin.computeJointJacobians(robot.model, data, q)
    rng = np.random.default_rng(3)
    links = list(robot.search_links)
    rows, forces = [], []
    for k in range(12):
        pushed = [links[k % len(links)]] + ([links[(5 * k + 3) % len(links)]] if k % 2 else [])
        delta_E, total = np.zeros(robot.nv), np.zeros(3)
        for link, magnitude in zip(pushed, (20.0, 12.0), strict=False):
            point, direction = _surface_push(robot, rng, link)
            dE, force, _ = _point_force(robot, data, link, point, direction, magnitude)
            delta_E, total = delta_E + dE, total + force
        rows.append(delta_E + rng.normal(scale=0.05, size=robot.nv))
        forces.append(total)
    delta_E = np.array(rows)
    delta_E[4, 7] = np.nan
    return np.repeat(q[None], len(rows), axis=0), delta_E, np.array(forces)


@pytest.mark.parametrize("weights", ["covariance", "noise", "uniform"])
def test_single_fit_compiled_equals_reference(g1: RobotModel, weights: str) -> None:
    """Covariance weights (a full triangular whitener) and diagonal ones, samples searched
    and not: the compiled χ² columns agree with numpy's, and so does everything after."""
    qs, delta_E, force = _samples(g1)
    locate = loc.LocateParams(weights=weights)
    located = loc.run_locate(g1, qs, delta_E, force, locate)
    rng = np.random.default_rng(4)
    factor = rng.normal(size=(g1.nv, g1.nv)) * 0.01
    noise = NoiseModel(np.full(g1.nv, 0.05), np.zeros((len(qs), g1.nv)),
                       covariance=factor @ factor.T + np.diag(np.full(g1.nv, 0.05**2)))
    params = ContactsParams(test_chi2=1.0, penalty=1.0)
    fast = run_contacts(g1, qs, delta_E, force, located, params, locate, noise)
    assert fast.tested.any() and np.isnan(fast.chi2[4, 0])
    _same(fast, run_contacts(g1, qs, delta_E, force, located, params, locate, noise,
                             reference=True))
