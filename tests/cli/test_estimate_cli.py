"""``vskin estimate / evaluate / cache`` end to end on an exact synthetic push (known answer)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tests.cli_helpers import run_cli
from virtualskin.pipeline.experiments import synthetic_dataset as syn

PUSH_LINK = "left_elbow_link"
DESIGN_COLUMNS = ["t", "fx", "fy", "fz", "link", "px", "py", "pz", "lx", "ly", "lz",
                  "link_raw", "cost", "margin", "contact", "mx", "my", "mz"]


@pytest.fixture(scope="module")
def synthetic(g1, tmp_path_factory):
    q = syn.standing_configuration(g1, seed=1)
    push = syn.inward_push(g1, PUSH_LINK, q, 30.0, start=0.8, end=1.6, seed=2)
    frame = syn.static_push_dataset(g1, [push], q, duration=2.0, rate_hz=500.0)
    return frame, push


@pytest.fixture()
def dataset(g1, synthetic, tmp_path):
    return syn.write_dataset(tmp_path / "ds", synthetic[0], g1)


def test_estimate_evaluate_cache_round(dataset, synthetic):
    frame, push = synthetic
    first = run_cli("estimate", dataset)
    assert first.exit_code == 0, first.output + first.stderr
    assert "state: computed (no cache)" in first.stderr
    assert "locate[dynamic]: computed (no cache)" in first.stderr
    table = pd.read_parquet(dataset / "estimates-dynamic.parquet")
    assert list(table.columns[:len(DESIGN_COLUMNS)]) == DESIGN_COLUMNS
    events = pd.read_parquet(dataset / "events-dynamic.parquet")
    assert events["link"].tolist() == [PUSH_LINK]
    assert abs(events["start"].iloc[0] - push.start) < 0.05
    on = table["contact"].to_numpy()
    assert set(table.loc[on, "link"]) == {PUSH_LINK} and set(table.loc[~on, "link"]) == {""}
    plateau = np.linalg.norm(frame[["truth.fx", "truth.fy", "truth.fz"]].to_numpy(), axis=1) > 29
    truth_point = frame[["truth.px", "truth.py", "truth.pz"]].to_numpy()[plateau]
    error = np.linalg.norm(table[["px", "py", "pz"]].to_numpy()[plateau] - truth_point, axis=1)
    assert np.median(error) < 1e-3
    assert np.allclose(table[["lx", "ly", "lz"]].to_numpy()[plateau], push.point_link, atol=2e-3)
    record = json.loads((dataset / "estimates-dynamic.json").read_text())
    assert record["params"]["locate"]["contact"] == "push"

    # a locate parameter changes: accel is reused, locate and track recompute
    second = run_cli("estimate", dataset, "--contact", "pull", "--name", "pulled")
    assert second.exit_code == 0, second.stderr
    assert "accel: reused" in second.stderr and "wrench[dynamic]: reused" in second.stderr
    assert "locate[pulled]: computed (no cache)" in second.stderr
    assert (dataset / "estimates-pulled.parquet").exists()
    third = run_cli("estimate", dataset, "--contact", "pull")
    assert "locate[dynamic]: reused" in third.stderr  # content-addressed: the pulled one
    fourth = run_cli("estimate", dataset, "--link", PUSH_LINK, "--link", "torso_link")
    assert "locate[dynamic]: computed (params changed)" in fourth.stderr
    assert "track[dynamic]: computed (input changed)" in fourth.stderr
    # dry run: says, writes nothing
    before = sorted(p.name for p in (dataset / "cache").iterdir())
    dry = run_cli("estimate", dataset, "--tare", "0.3", "--dry-run")
    assert dry.exit_code == 0
    assert "wrench[dynamic]: would compute (params changed)" in dry.stderr
    assert "accel: would reuse" in dry.stderr
    assert sorted(p.name for p in (dataset / "cache").iterdir()) == before

    # a corrupt artifact is detected, said and recomputed
    key = json.loads((dataset / "estimates-dynamic.json").read_text())["stages"]["locate"]
    locate_file = dataset / "cache" / f"locate-{key}.parquet"
    locate_file.write_bytes(locate_file.read_bytes()[:-100])
    listing = run_cli("cache", "list", dataset)
    assert "corrupt" in listing.output
    rerun = run_cli("estimate", dataset, "--link", PUSH_LINK, "--link", "torso_link")
    assert "locate[dynamic]: computed (corrupt artifact)" in rerun.stderr
    assert "track[dynamic]: reused" in rerun.stderr

    metrics_run = run_cli("evaluate", dataset)
    assert metrics_run.exit_code == 0, metrics_run.stderr
    metrics = json.loads((dataset / "metrics-dynamic.json").read_text())
    assert metrics["link_accuracy"] == 1.0
    assert metrics["point_err_median_m"] < 1e-3
    assert metrics["force_rel_err_median"] < 1e-3
    assert metrics["false_force_rms_n"] < 0.1
    assert metrics["plateau_samples"] > 250
    assert "link accuracy (tracked)" in metrics_run.output

    cleared = run_cli("cache", "clear", dataset)
    assert cleared.exit_code == 0 and "removed" in cleared.output
    assert "cache is empty" in run_cli("cache", "list", dataset).output


def test_variants_and_no_tare(dataset):
    result = run_cli("estimate", dataset, "--variant", "static", "--variant", "momentum",
                     "--no-tare")
    assert result.exit_code == 0, result.stderr
    assert "accel-static: computed" in result.stderr
    assert "momentum[momentum]: computed" in result.stderr
    for label in ("static", "momentum"):
        events = pd.read_parquet(dataset / f"events-{label}.parquet")
        assert events["link"].tolist() == [PUSH_LINK]
    record = json.loads((dataset / "estimates-momentum.json").read_text())
    assert record["params"]["momentum"]["tare_s"] is None
    mesh = run_cli("estimate", dataset, "--geometry", "mesh", "--name", "mesh")
    assert mesh.exit_code == 0, mesh.stderr
    assert "locate[mesh]: computed (no cache)" in mesh.stderr
    table = pd.read_parquet(dataset / "estimates-mesh.parquet")
    on = table["contact"].to_numpy()
    assert (table.loc[on, "link"] == PUSH_LINK).mean() > 0.95
    # --max-contacts 1: one contact slot, no search; its parameter recorded
    single = run_cli("estimate", dataset, "--max-contacts", "1", "--name", "k1")
    assert single.exit_code == 0, single.stderr
    record = json.loads((dataset / "estimates-k1.json").read_text())
    assert record["params"]["contacts"]["max_contacts"] == 1
    k1 = pd.read_parquet(dataset / "estimates-k1.parquet")
    assert "c1.link" not in k1.columns and (k1.loc[on, "c0.link"] == PUSH_LINK).mean() > 0.95
    too_many = run_cli("estimate", dataset, "--max-contacts", "4")
    assert too_many.exit_code == 1 and "error:" in too_many.stderr and "1<=x<=3" in too_many.stderr


def test_bad_input(dataset, synthetic, g1, tmp_path):
    bad_variant = run_cli("estimate", dataset, "--variant", "kalman")
    assert bad_variant.exit_code == 1 and "kalman" in bad_variant.stderr
    bad_link = run_cli("estimate", dataset, "--link", "elbow")
    assert bad_link.exit_code == 1
    assert "error: link 'elbow' does not exist in g1" in bad_link.stderr
    no_torque = synthetic[0].drop(columns=[c for c in synthetic[0].columns
                                           if c.startswith("tau.")])
    path = syn.write_dataset(tmp_path / "no_tau", no_torque, g1)
    result = run_cli("estimate", path)
    assert result.exit_code == 1 and "error:" in result.stderr and "tau." in result.stderr
    no_ft = synthetic[0].drop(columns=[c for c in synthetic[0].columns if c.startswith("ft.")])
    path = syn.write_dataset(tmp_path / "no_ft", no_ft, g1)
    result = run_cli("estimate", path)
    assert result.exit_code == 1 and "error:" in result.stderr and "ft." in result.stderr
    both = run_cli("estimate", dataset, "--tare", "0.3", "--no-tare")
    assert both.exit_code == 1 and "exclude each other" in both.stderr
    no_estimates = run_cli("evaluate", dataset, "--variant", "static")
    assert no_estimates.exit_code == 1 and "no estimates for 'static'" in no_estimates.stderr
    assert "Traceback" not in result.output + result.stderr
    from virtualskin.errors import PipelineError
    from virtualskin.pipeline import estimate

    with pytest.raises(PipelineError, match="unknown option"):
        estimate(dataset, solvr="numpy")
    with pytest.raises(PipelineError, match="variant 'kalman' does not exist"):
        estimate(dataset, ("kalman",))


def test_fit_warnings():
    from virtualskin.pipeline.estimate import fit_warnings

    n = 100
    table = pd.DataFrame({"t": np.arange(n) * 0.01, "fx": 20.0, "fy": 0.0, "fz": 0.0,
                          "mx": 0.0, "my": 0.0, "mz": 0.0, "contact": True, "link": "a",
                          "margin": 0.05, "link_raw": "a", "runner_up": "b"})
    events = pd.DataFrame({"start": [0.0], "end": [0.99], "link": ["a"]})
    assert fit_warnings(table, events) == []
    table["mz"] = 2.0  # 10 cm × |F|
    assert "large residual moment" in fit_warnings(table, events)[0]
    table["mz"] = 0.0
    table["margin"] = 0.001
    warning = fit_warnings(table, events)[0]
    assert "ambiguous" in warning and "'b'" in warning
    # where another link wins the sample, its runner-up is the event's own link: the rival
    # named is the winner, never the event's link itself
    table["link_raw"] = "c"
    table["runner_up"] = "a"
    warning = fit_warnings(table, events)[0]
    assert "to 'c'" in warning and "to 'a'" not in warning
