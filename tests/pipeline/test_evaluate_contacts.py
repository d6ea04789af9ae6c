"""The ``contacts`` metrics of evaluate on hand-made tables of several contacts with known answers."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tests.cli_helpers import run_cli
from virtualskin.data import schema
from virtualskin.errors import PipelineError
from virtualskin.pipeline.evaluate import (
    EvaluateParams,
    evaluate_dataset,
    evaluate_frames,
    match_contacts,
    match_cost,
)
from virtualskin.pipeline.experiments import synthetic_dataset as syn

RATE = 100.0
N = 600
POINT = {"a": [0.0, 0.0, 1.0], "b": [0.5, 0.0, 1.0], "c": [0.0, 0.3, 0.5],
         "e": [0.0, -0.3, 0.5]}
"""[m] world: the true point of each link's contact."""


def _truth() -> pd.DataFrame:
    """Truth of 6 s at 100 Hz, two slots, samples by index:

    slot 0: ``a`` 10 N along x on [100, 400), then ``c`` 5 N along z on [500, 550);
    slot 1: ``b`` along y on [200, 300), ramping 2, 4, …, 20 N over [200, 210) then 20 N
    (plateau from 209: 18 N < 0.95 · 20 N ≤ 20 N), then ``e`` 8 N along −x on [520, 550).
    Plateau: single [100, 200) ∪ [300, 400) ∪ [500, 520) (220), two contacts [209, 300) ∪
    [520, 550) (121); [200, 209) is b's ramp."""
    force = np.zeros((N, 2, 3))
    link = np.full((N, 2), "", dtype=object)
    force[100:400, 0, 0], link[100:400, 0] = 10.0, "a"
    force[500:550, 0, 2], link[500:550, 0] = 5.0, "c"
    force[200:300, 1, 1] = np.minimum(2.0 * np.arange(1, 101), 20.0)
    link[200:300, 1] = "b"
    force[520:550, 1, 0], link[520:550, 1] = -8.0, "e"
    point = np.full((N, 2, 3), np.nan)
    for name, xyz in POINT.items():
        point[link == name] = xyz
    columns: dict[str, object] = {"t": np.arange(N) / RATE}
    for k in range(2):
        names = schema.truth_contact_columns(k)
        for j in range(3):
            columns[names[j]] = force[:, k, j]
            columns[names[3 + j]] = point[:, k, j]
        columns[names[6]] = link[:, k].astype(str)
    strongest = np.argmax(np.linalg.norm(force, axis=2), axis=1)
    rows = np.arange(N)
    for j, name in enumerate(schema.TRUTH_FORCE_COLUMNS):
        columns[name] = force[:, :, j].sum(axis=1)
    for j, name in enumerate(schema.TRUTH_POINT_COLUMNS):
        columns[name] = point[rows, strongest, j]
    columns[schema.TRUTH_LINK] = link[rows, strongest].astype(str)
    return pd.DataFrame(columns)


def _estimates() -> pd.DataFrame:
    """Estimates with slots in the other order than the truth's (c0 ``b``, c1 ``a`` while
    both act), and known faults:

    - ``b`` 22 N (relative error 0.1) at 0.02 m from its point; ``a`` 10 N with 0.5 N
      along z (0.05) at 0.04 m; ``c`` exact at 0.05 m;
    - [209, 230): ``d`` (a wrong link, 15 N along x: 0.5; 0.583 m from a's point) instead
      of ``a``: the pair {b, d} is wrong on 21 of the 91 plateau samples of {a, b};
    - [300, 310): a phantom second contact ``f`` next to ``a``;
    - [520, 550): only ``c``, ``e`` missed (one contact of two)."""
    link = np.full((N, 2), "", dtype=object)
    force = np.full((N, 2, 3), np.nan)
    point = np.full((N, 2, 3), np.nan)

    def put(rows: slice, slot: int, name: str, f: list[float], p: list[float]) -> None:
        link[rows, slot] = name
        force[rows, slot] = f
        point[rows, slot] = p

    put(slice(100, 200), 0, "a", [10.0, 0.0, 0.5], [0.0, 0.0, 1.04])
    put(slice(200, 300), 0, "b", [0.0, 22.0, 0.0], [0.5, 0.02, 1.0])
    put(slice(200, 300), 1, "a", [10.0, 0.0, 0.5], [0.0, 0.0, 1.04])
    put(slice(209, 230), 1, "d", [15.0, 0.0, 0.0], [0.5, 0.0, 1.3])
    put(slice(300, 400), 0, "a", [10.0, 0.0, 0.5], [0.0, 0.0, 1.04])
    put(slice(300, 310), 1, "f", [1.0, 0.0, 0.0], [0.1, 0.0, 1.0])
    put(slice(500, 550), 0, "c", [0.0, 0.0, 5.0], [0.0, 0.35, 0.5])
    count = (link != "").sum(axis=1)
    columns: dict[str, object] = {name: np.full(N, np.nan)
                                  for name in schema.estimates_columns(2)}
    columns["t"] = np.arange(N) / RATE
    total = np.nansum(force, axis=1)
    for j, name in enumerate(schema.ESTIMATE_FORCE_COLUMNS):
        columns[name] = total[:, j]
    for j, name in enumerate(schema.ESTIMATE_POINT_COLUMNS):
        columns[name] = point[:, 0, j]
    columns["link"] = columns["link_raw"] = columns["runner_up"] = link[:, 0].astype(str)
    columns["contact"] = count > 0
    columns[schema.CONTACT_COUNT] = count.astype(np.int64)
    for k in range(2):
        names = schema.contact_columns(k)
        columns[names[0]] = link[:, k].astype(str)
        for j in range(3):
            columns[names[1 + j]] = force[:, k, j]
            columns[names[4 + j]] = point[:, k, j]
    return pd.DataFrame(columns)[list(schema.estimates_columns(2))]


def test_matching_pairs_links_first_then_points():
    truth_link = np.array(["x", "y"])
    truth_point = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])

    def match(link: list[str], point: np.ndarray) -> list[tuple[int, int]]:
        return match_contacts(match_cost(truth_link, truth_point, np.array(link, dtype=str),
                                         point))

    # the links name the pairs even against the points
    assert match(["y", "x"], truth_point.copy()) == [(0, 1), (1, 0)]
    # no link in common: the nearer points pair; a NaN point costs 10 m
    near = truth_point[::-1] + 0.01
    assert match(["u", "v"], near) == [(0, 1), (1, 0)]
    assert match(["u", "v"], np.array([[np.nan] * 3, [0.9, 0.0, 0.0]])) == [(0, 0), (1, 1)]
    cost = match_cost(truth_link, truth_point, np.array(["x", "v"]), near)
    assert cost == pytest.approx(np.array([[0.0, 1000.0], [1000.0, 1000.0]])
                                 + np.linalg.norm(truth_point[:, None] - near[None], axis=2))
    # one link right: it pairs, the other true contact stays unmatched
    assert match(["y"], np.array([[0.0, 0.0, 0.0]])) == [(1, 0)]
    assert match([], np.zeros((0, 3))) == []


def test_two_contacts_scored_with_known_answers():
    metrics = evaluate_frames(_estimates(), _truth(), EvaluateParams(tare_s=0.5))
    c = metrics["contacts"]
    assert (c["truth_slots"], c["slots"]) == (2, 2)
    assert (c["plateau_samples"], c["single_samples"], c["multi_samples"]) == (341, 220, 121)
    # count wrong: the phantom (10) and the missed e (30)
    assert c["count_right"] == pytest.approx(301 / 341)
    assert c["phantom"] == pytest.approx(10 / 220)
    episodes = c["multi_episodes"]
    assert episodes["count"] == 2 and episodes["both_right"] == 0.5
    first, second = episodes["per_episode"]
    assert first == {"truth_links": ["a", "b"], "start": 2.0, "end": 2.99, "links": ["a", "b"],
                     "right": True, "plateau_samples": 91}
    assert second == {"truth_links": ["c", "e"], "start": 5.2, "end": 5.49, "links": ["c"],
                      "right": False, "plateau_samples": 30}
    # per true contact on the two-contact plateau: a wrong 21 times, e missed 30 times
    assert c["links_right"] == pytest.approx((242 - 51) / 242) and c["multi_contacts"] == 242
    # matched pairs: b 91 × 0.1, a 70 × 0.05, d↔a 21 × 0.5, c 30 × 0; by slot order (c0 with
    # truth slot 0) the median would be b against a
    assert c["matched_contacts"] == c["point_matches"] == 212
    assert c["force_rel_err_median"] == pytest.approx(0.1)
    # points: b 91 × 0.02, a 70 × 0.04, c 30 × 0.05, d 21 × 0.583: the 106th/107th are 0.04
    assert c["point_err_median_m"] == pytest.approx(0.04)


def test_tables_without_slots_score_as_one_slot():
    """An estimate without ``c<k>.*``: its tracked ``link``, point and total force are one
    slot, its ``contact`` flag the number; a dataset without ``truth.<k>.*``: its single
    truth columns are one slot. The metrics outside ``contacts`` do not read the slots."""
    truth, estimates = _truth(), _estimates()
    old = estimates.drop(columns=[schema.CONTACT_COUNT, *(
        c for k in range(2) for c in schema.contact_columns(k))])
    metrics = evaluate_frames(old, truth, EvaluateParams(tare_s=0.5))
    with_slots = evaluate_frames(estimates, truth, EvaluateParams(tare_s=0.5))
    assert ({k: v for k, v in metrics.items() if k != "contacts"}
            == {k: v for k, v in with_slots.items() if k != "contacts"})
    c = metrics["contacts"]
    assert (c["truth_slots"], c["slots"]) == (2, 1)
    assert c["count_right"] == pytest.approx(220 / 341) and c["phantom"] == 0.0
    assert c["multi_episodes"]["count"] == 2 and c["multi_episodes"]["both_right"] == 0.0
    # b against the total force: (15, 22, 0) on [209, 230), (10, 22, 0.5) on [230, 300);
    # c against the total (0, 0, 5): exact. The 61st of 121 is (10, 2, 0.5) / 20
    assert c["matched_contacts"] == 121
    assert c["force_rel_err_median"] == pytest.approx(np.linalg.norm([10, 2, 0.5]) / 20)
    assert c["point_err_median_m"] == pytest.approx(0.02)

    # one push of a (rows [300, 450)) in the single truth columns, the estimate with its
    # phantom f on the first 10 samples
    rows = slice(300, 450)
    single = truth.drop(columns=[c for k in range(2) for c in schema.truth_contact_columns(k)])
    metrics = evaluate_frames(estimates.iloc[rows].reset_index(drop=True),
                              single.iloc[rows].reset_index(drop=True),
                              EvaluateParams(tare_s=0.5))
    c = metrics["contacts"]
    assert (c["truth_slots"], c["slots"]) == (1, 2)
    assert c["plateau_samples"] == c["single_samples"] == metrics["plateau_samples"] == 100
    assert c["phantom"] == pytest.approx(0.1) and c["count_right"] == pytest.approx(0.9)
    assert c["multi_samples"] == 0 and c["multi_episodes"] == {
        "count": 0, "both_right": None, "per_episode": []}
    assert c["force_rel_err_median"] is None and c["point_err_median_m"] is None


def test_damaged_contact_columns_are_one_error():
    truth, estimates = _truth(), _estimates()
    with pytest.raises(PipelineError, match=r"missing truth\.1\.link\)"):
        evaluate_frames(estimates, truth.drop(columns=["truth.1.link"]))
    with pytest.raises(PipelineError, match=r"missing c1\.px\)"):
        evaluate_frames(estimates.drop(columns=["c1.px"]), truth)
    with pytest.raises(PipelineError, match=r"missing contacts\)"):
        evaluate_frames(estimates.drop(columns=[schema.CONTACT_COUNT]), truth)
    with pytest.raises(PipelineError, match="not numbers"):
        evaluate_frames(estimates.assign(**{"c0.fx": "x"}), truth)


def test_evaluate_prints_and_writes_the_contacts_block(g1, tmp_path):
    q = syn.standing_configuration(g1, seed=1)
    frame = syn.static_push_dataset(g1, [], q, duration=N / RATE, rate_hz=RATE)
    truth = _truth()
    assert np.allclose(frame["t"].to_numpy(), truth["t"].to_numpy())
    frame = pd.concat([frame.drop(columns=[c for c in truth.columns if c in frame.columns
                                           and c != "t"]),
                       truth.drop(columns=["t"])], axis=1)
    dataset = syn.write_dataset(tmp_path / "ds", frame, g1)
    _estimates().to_parquet(schema.estimates_path(dataset, "dynamic"), index=False)
    metrics = evaluate_dataset(dataset)
    written = json.loads(schema.metrics_path(dataset, "dynamic").read_text())
    assert written["contacts"] == metrics["contacts"]
    assert written["contacts"]["count_right"] == pytest.approx(301 / 341)
    printed = run_cli("evaluate", dataset)
    assert printed.exit_code == 0, printed.stderr
    lines = printed.output.splitlines()
    block = lines[lines.index("contacts:") + 1:]
    rows = {line.split("  ")[0]: line.split()[-2:] for line in block[:6]}
    assert rows == {"number of contacts right": ["0.8827", "341"],
                    "phantom second contact": ["0.04545", "220"],
                    "multi-contact episodes right": ["0.5", "2"],
                    "links right (per contact)": ["0.7893", "242"],
                    "median relative force error": ["0.1", "212"],
                    "median point error [m]": ["0.04", "212"]}
    # a damaged slot: one error line, the metrics written before left as they were
    before = schema.metrics_path(dataset, "dynamic").read_bytes()
    _estimates().drop(columns=["c1.fz"]).to_parquet(schema.estimates_path(dataset, "dynamic"),
                                                     index=False)
    broken = run_cli("evaluate", dataset)
    assert broken.exit_code == 1 and "Traceback" not in broken.stderr
    errors = [line for line in broken.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "missing c1.fz" in errors[0]
    assert schema.metrics_path(dataset, "dynamic").read_bytes() == before
    # one slot on both sides: no block
    single = frame.drop(columns=[c for k in range(2) for c in schema.truth_contact_columns(k)])
    plain = syn.write_dataset(tmp_path / "single", single, g1)
    _estimates().drop(columns=[schema.CONTACT_COUNT, *(
        c for k in range(2) for c in schema.contact_columns(k))]).to_parquet(
        schema.estimates_path(plain, "dynamic"), index=False)
    printed = run_cli("evaluate", plain)
    assert printed.exit_code == 0, printed.stderr
    assert "contacts:" not in printed.output.splitlines()
    assert json.loads(schema.metrics_path(plain, "dynamic").read_text())["contacts"]["slots"] == 1
