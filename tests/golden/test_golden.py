"""Golden test: a fixed simulated log, converted and estimated, gives the tables it gave before.

``push.mcap`` is ``vskin simulate push --link left_elbow_link --magnitude 20 --start 0.8
--hold 1.0 --duration 3 --mismatch 0.05 --seed 3`` (realistic sensors). ``expected/`` holds
the estimates and events tables that commit 6bf0903 produced from it, before the
architecture step: a refactor must reproduce every column to 1e-9. The run pins locate's
row weights of that time (``weights="noise"``; the default became the full covariance in
issue 16), so that it keeps guarding the same computation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

GOLDEN = Path(__file__).parent
VARIANTS = ("dynamic", "static", "momentum")


@pytest.fixture(scope="module")
def estimated(tmp_path_factory, g1):
    from virtualskin.data import convert_log
    from virtualskin.pipeline.estimate import EstimateParams, estimate
    from virtualskin.pipeline.stages.locate import LocateParams

    dataset = tmp_path_factory.mktemp("golden") / "push"
    convert_log(GOLDEN / "push.mcap", g1, dataset)
    estimate(dataset, VARIANTS, robot=g1, log=None,
             params=EstimateParams(locate=LocateParams(weights="noise")))
    return dataset


def _assert_same(got: pd.DataFrame, want: pd.DataFrame, what: str) -> None:
    assert list(got.columns)[:len(want.columns)] == list(want.columns), what  # new columns go last
    assert len(got) == len(want), what
    for column in want.columns:
        a, b = got[column].to_numpy(), want[column].to_numpy()
        if np.issubdtype(b.dtype, np.number) and b.dtype != bool:
            np.testing.assert_allclose(a.astype(float), b.astype(float), rtol=1e-9, atol=1e-9,
                                       equal_nan=True, err_msg=f"{what}: {column}")
        else:
            assert (a == b).all(), f"{what}: {column} differs"


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("table", ["estimates", "events"])
def test_tables_match_the_golden_run(estimated, variant, table):
    got = pd.read_parquet(estimated / f"{table}-{variant}.parquet")
    want = pd.read_parquet(GOLDEN / "expected" / f"{table}-{variant}.parquet")
    _assert_same(got, want, f"{table}-{variant}")


def test_golden_run_has_the_push():
    """The fixture itself is meaningful: the dynamic variant finds one event on the elbow."""
    events = pd.read_parquet(GOLDEN / "expected" / "events-dynamic.parquet")
    assert list(events["link"]) == ["left_elbow_link"]
    assert 15.0 < float(events["force_mean_n"].iloc[0]) < 22.0
