"""Synthetic dataset folders for the report tests (built once per session)."""

from __future__ import annotations

import pytest

from tests.reports.synthetic import write_synthetic_dataset


@pytest.fixture(scope="session")
def dataset(g1, tmp_path_factory):
    """One variant (dynamic) with truth: two pulls, two events."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "one", g1)


@pytest.fixture(scope="session")
def dataset_variants(g1, tmp_path_factory):
    """dynamic, static and momentum estimates with truth; one pull, one event."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "three", g1,
                                   variants=("dynamic", "static", "momentum"), pulls=1)


@pytest.fixture(scope="session")
def dataset_no_truth(g1, tmp_path_factory):
    """A real-robot-like dataset: no truth.* columns, no metrics; one push, one event."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "real", g1, truth=False,
                                   pulls=1)
