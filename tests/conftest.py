"""Shared fixtures: robot models are loaded once per session (URDF parsing and MuJoCo builds)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def g1():
    from virtualskin.models.robot import RobotModel

    return RobotModel.load("g1")


@pytest.fixture(scope="session")
def robots():
    from virtualskin.models.robot import RobotModel

    return {name: RobotModel.load(name) for name in ("g1", "talos", "icub")}
