"""The estimator's orchestration: stage graphs of the registry, keys that cannot go stale."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from virtualskin.errors import PipelineError
from virtualskin.pipeline.estimate import VARIANTS, estimate
from virtualskin.pipeline.stages.registry import STAGES, check_variant, provider

GOLDEN_LOG = Path(__file__).parents[1] / "golden" / "push.mcap"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from virtualskin.data import convert_log
    from virtualskin.models.robot import RobotModel

    robot = RobotModel.load("g1")
    path = tmp_path_factory.mktemp("estimate") / "push"
    convert_log(GOLDEN_LOG, robot, path)
    estimate(path, ("dynamic",), robot=robot, log=None)
    return path


def _statuses(results):
    return {run.stage: run.status for run in results[0].runs}


def test_every_variant_is_a_graph_whose_inputs_are_provided():
    for variant in VARIANTS:
        stages = check_variant(variant)
        assert stages[0].name == "state" and stages[-1].provides == "track"
        assert provider(variant, "wrench").provides == "wrench"
    assert provider("momentum", "wrench") is STAGES["momentum"]
    assert "accel" not in {stage.provides for stage in check_variant("momentum")}
    with pytest.raises(PipelineError, match="variants: dynamic, static, momentum"):
        check_variant("kalman")


def test_a_rerun_reuses_every_stage(dataset):
    results = estimate(dataset, ("dynamic",), dry_run=True, log=None)
    assert set(_statuses(results).values()) == {"would reuse"}


def test_changing_the_fitted_geometry_invalidates_locate_and_track(dataset):
    """The locate key hashes the searched links' fitted ellipsoids: a refit (here one link's
    semi-axes 1 % longer) recomputes locate and what follows it (contacts, track), and only
    them."""
    from virtualskin.models.geometry import Ellipsoid
    from virtualskin.models.robot import RobotModel

    robot = RobotModel.load("g1")
    link = "left_elbow_link"
    geometry = robot.geometry[link]
    ellipsoid = geometry.ellipsoid
    robot.geometry[link] = replace(geometry, ellipsoid=Ellipsoid(
        ellipsoid.center, ellipsoid.rotation, np.asarray(ellipsoid.semi_axes) * 1.01))
    statuses = _statuses(estimate(dataset, ("dynamic",), robot=robot, dry_run=True, log=None))
    assert statuses == {"state": "would reuse", "accel": "would reuse",
                        "wrench": "would reuse", "locate": "would compute",
                        "contacts": "would compute", "track": "would compute"}
    unchanged = RobotModel.load("g1")
    assert set(_statuses(estimate(dataset, ("dynamic",), robot=unchanged, dry_run=True,
                                  log=None)).values()) == {"would reuse"}


def test_the_code_of_a_stage_versions_its_artifacts(dataset, monkeypatch):
    """A stage's key takes the hash of its module's source: an edit recomputes it and what
    follows it, nothing upstream."""
    import sys

    estimate_module = sys.modules["virtualskin.pipeline.estimate"]
    real = estimate_module.code_version

    def edited(module: str) -> str:
        return real(module) + ("-edited" if module.endswith(".wrench") else "")

    monkeypatch.setattr(estimate_module, "code_version", edited)
    statuses = _statuses(estimate(dataset, ("dynamic",), dry_run=True, log=None))
    assert statuses == {"state": "would reuse", "accel": "would reuse",
                        "wrench": "would compute", "locate": "would compute",
                        "contacts": "would compute", "track": "would compute"}


def test_threads_do_not_change_the_estimates(dataset, tmp_path):
    import shutil

    import pandas as pd

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    one = estimate(copy, ("dynamic",), threads=1, force=True, log=None)[0].estimates
    two = pd.read_parquet(dataset / "estimates-dynamic.parquet")
    pd.testing.assert_frame_equal(one, two)
