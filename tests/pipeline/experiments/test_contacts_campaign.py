"""The several-contacts campaign (issue 17): pooling, bars, outputs, and the two-hands bars on simulated logs.

Default tier: pooling of hand-built ``metrics-<label>.json`` dicts (evaluate's ``contacts``
block) against the numbers worked out by hand, the bars at and past their bounds, the
tables, the campaign folder's marker, the copy of a given dataset (its source untouched),
the entry's one error line, and a short ``vskin bench`` (the search runs on two pushes at
once; on a single push it should not). ``-m slow``: the bars of issue 17 on the
simulated ``two-hands`` scenario (realistic sensors, 5 % mismatch, seeds
``VSKIN_CONTACTS_SEEDS``, default 401-406), about 4 minutes per seed on one core.
"""

from __future__ import annotations

import hashlib
import json
import os

import pytest

from virtualskin.errors import PipelineError
from virtualskin.files import OutputError
from virtualskin.pipeline.experiments import contacts as camp

SEEDS = tuple(int(s) for s in os.environ.get("VSKIN_CONTACTS_SEEDS", "401,402,403,404,405,406").split(","))


# --------------------------------------------------------------------------- synthetic metrics
def _row(truth, links, right):
    return {"truth_links": list(truth), "start": 1.0, "end": 3.0, "links": list(links),
            "right": right, "plateau_samples": 100}


def _single(truth, link, *, ambiguous=False):
    return {"truth_link": truth, "start": 0.0, "end": 1.0, "link": link, "link_set": link,
            "probability": 0.9, "right_strict": link == truth and not ambiguous,
            "right_set": link == truth, "ambiguous": ambiguous}


def _bins():
    return [{"low": k / 10, "high": (k + 1) / 10, "events": 0, "right": 0, "fraction": None,
             "mean_probability": None} for k in range(10)]


def _metrics(rows, *, plateau, count_right, single, phantom, force, point, episodes=()):
    episodes = list(episodes)
    n = len(episodes)
    return {"plateau_samples": 10 * plateau,  # not the contacts block's: never the weight
            "episodes": {"count": n,
                         "strict": sum(e["right_strict"] for e in episodes) / n if n else None,
                         "per_episode": episodes},
            "reliability": _bins(), "link_accuracy": 0.5,
            "contacts": {"truth_slots": 2, "slots": 2, "plateau_samples": plateau,
                         "count_right": count_right, "single_samples": single,
                         "phantom": phantom, "multi_samples": 50,
                         "multi_episodes": {"count": len(rows), "per_episode": rows,
                                            "both_right": (sum(r["right"] for r in rows)
                                                           / len(rows)) if rows else None},
                         "force_rel_err_median": force, "point_err_median_m": point}}


ARMS = ("left_elbow_link", "right_elbow_link")
TORSO_ARM = ("torso_link", "right_elbow_link")


@pytest.fixture()
def two_logs():
    a = _metrics([_row(ARMS, ARMS, True), _row(TORSO_ARM, ("torso_link", "pelvis"), False)],
                 plateau=300, count_right=0.9, single=200, phantom=0.01, force=0.10,
                 point=0.02, episodes=[_single("torso_link", "torso_link")])
    b = _metrics([_row(ARMS, ARMS, True), _row(TORSO_ARM, TORSO_ARM, True)],
                 plateau=100, count_right=0.5, single=0, phantom=None, force=0.30,
                 point=0.04, episodes=[_single("torso_link", "pelvis")])
    return {"401": a, "402": b}


def test_two_hands_pooling_weights_shares_by_their_samples(two_logs):
    v = camp.pool_two_hands(two_logs)
    assert v.multi_episodes == 4
    assert v.both_right == pytest.approx(3 / 4)
    assert v.count_right == pytest.approx((300 * 0.9 + 100 * 0.5) / 400)  # 0.8, not 0.7
    assert v.phantom == pytest.approx(0.01)  # the log without single samples does not count
    assert v.force_rel_err_median == pytest.approx(0.20)  # median of the per-log medians
    assert v.point_err_median_m == pytest.approx(0.03)
    assert v.single_strict == pytest.approx(0.5)
    assert [r["key"] for r in v.rows] == ["401", "401", "402", "402"]


def test_metrics_without_a_contacts_block_are_refused(two_logs):
    del two_logs["402"]["contacts"]
    with pytest.raises(PipelineError, match="metrics of 402 have no 'contacts'"):
        camp.pool_two_hands(two_logs)


def _campaign(kind, variants, runs=()):
    config = (camp.TwoHandsConfig(seeds=(401, 402)) if kind == "two-hands"
              else camp.PhantomConfig(datasets=("/a/seed-1/dataset",)))
    return camp.ContactsCampaign(kind, config, list(runs), variants)


def test_two_hands_bars_at_and_past_their_bounds(two_logs):
    v = camp.pool_two_hands(two_logs)  # 0.75 both right, 0.8 count right, 20 % force
    misses = camp.check_two_hands(_campaign("two-hands", {"fused": v}))
    assert len(misses) == 2
    assert "both links right 0.75 < 0.8" in misses[0]
    assert "count right 0.8 < 0.9" in misses[1]  # 20 % force is at the bar: it holds
    loose = camp.ContactsBars(both_right_min=0.75, count_right_min=0.8,
                              force_rel_err_median_max=0.199)
    assert camp.check_two_hands(_campaign("two-hands", {"fused": v}), loose) == [
        "median force error per contact 0.2 > 0.199"]
    fell = camp.ContactsRun("402", "", reused=False, fell=True, seconds=1.0)
    assert "fell: seeds 402" in camp.check_two_hands(
        _campaign("two-hands", {"fused": v}, [fell]), camp.ContactsBars(None, None, None))
    text = camp.format_two_hands(_campaign("two-hands", {"fused": v}), camp.ContactsBars())
    assert "| fused | 3 / 4 (75 %) | 80 % | 20 % | 3 cm | 1 % | 50 % |" in text
    assert ("| 401 | torso_link + right_elbow_link | 1.00 | 3.00 | torso_link + pelvis | no |"
            in text)
    assert "Bars (fused): MISSED" in text
    json.dumps(_campaign("two-hands", {"fused": v}).to_dict())


def test_no_phantom_pooling_and_the_drop_of_episode_accuracy(two_logs):
    default = {"a": two_logs["401"], "b": two_logs["402"]}
    k1 = {key: json.loads(json.dumps(m)) for key, m in default.items()}
    k1["b"]["episodes"]["per_episode"] = [_single("torso_link", "torso_link")]
    k1["a"]["contacts"]["phantom"] = 0.0
    v = camp.pool_no_phantoms(default, k1)
    assert v.episodes == 2
    assert (v.strict, v.strict_k1) == (0.5, 1.0)
    assert (v.majority, v.majority_k1) == (0.5, 1.0)
    assert v.strict_drop == pytest.approx(0.5) and v.majority_drop == pytest.approx(0.5)
    assert (v.phantom, v.phantom_k1) == (pytest.approx(0.01), 0.0)
    campaign = _campaign("no-phantoms", {"fused": v})
    misses = camp.check_no_phantoms(campaign)
    assert [m.split(" 0.5 ")[0] for m in misses] == ["strict episode accuracy drop",
                                                     "majority episode accuracy drop"]
    assert camp.check_no_phantoms(campaign, camp.ContactsBars(phantom_max=0.009,
                                                              episode_drop_max=0.5)) == [
        "phantom share 0.01 > 0.009"]
    assert "| fused | 2 | 1 % | 0 % | 50 % | 100 % | 50 % | 100 % |" in camp.format_no_phantoms(
        campaign)
    assert json.loads(json.dumps(campaign.to_dict()))["variants"]["fused"]["strict_drop"] == 0.5
    with pytest.raises(PipelineError, match="different datasets"):
        camp.pool_no_phantoms(default, {"a": k1["a"]})


# --------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("make, needle", [
    (lambda: camp.TwoHandsConfig(seeds=()), "at least one seed"),
    (lambda: camp.TwoHandsConfig(variants=("fast",)), "unknown variant 'fast'; variants: "),
    (lambda: camp.PhantomConfig(datasets=()), "at least one dataset"),
    (lambda: camp.PhantomConfig(datasets=("x",), contact="poke"),
     "unknown contact 'poke'; choices: auto, push, pull"),
])
def test_bad_config_names_the_value(make, needle):
    with pytest.raises(PipelineError, match=needle):
        make()


def test_single_contact_params_force_one_contact_and_nothing_else():
    from virtualskin.pipeline.estimate import make_params

    params = make_params(contact="pull")
    single = camp.single_contact_params(params)
    assert single.contacts.max_contacts == 1 and params.contacts.max_contacts == 2
    assert single.locate == params.locate and single.track == params.track


def test_contact_direction_from_the_hard_campaigns_stamp(tmp_path):
    run = tmp_path / "hard-motion" / "seed-3"
    (run / "dataset").mkdir(parents=True)
    assert camp.contact_of(run / "dataset") == "push"  # no stamp
    (run / "stamp.json").write_text(json.dumps({"scenario": "hard-motion"}))
    assert camp.contact_of(run / "dataset") == "pull"
    assert camp.contact_of(run / "dataset", "push") == "push"
    assert camp.dataset_key(run / "dataset") == "hard-motion-seed-3"


# --------------------------------------------------------------------------- outputs
def test_the_campaign_folder_is_new_empty_or_its_own(tmp_path):
    config = camp.TwoHandsConfig(name="th")
    foreign = tmp_path / "th"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a contacts campaign folder"):
        camp._open_root(tmp_path, "two-hands", config)
    assert (foreign / "notes.txt").read_text() == "mine"
    (foreign / "notes.txt").unlink()
    root = camp._open_root(tmp_path, "two-hands", config)  # empty: taken, marked unfinished
    record = json.loads((root / camp.CAMPAIGN_FILE).read_text())
    assert (record["format"], record["done"]) == (camp.CAMPAIGN_FORMAT, False)
    (root / "seed-1").mkdir()  # an interrupted run: the folder is still recognised
    assert camp._open_root(tmp_path, "two-hands", config) == root


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_given_dataset_is_copied_never_written(g1, tmp_path):
    from virtualskin.pipeline.experiments import synthetic_dataset as syn

    q = syn.standing_configuration(g1, seed=1)
    push = syn.inward_push(g1, "torso_link", q, 20.0, 0.2, 0.6, seed=1)
    source = syn.write_dataset(tmp_path / "run" / "dataset",
                               syn.static_push_dataset(g1, [push], q, duration=0.8), g1)
    before = {name: _sha(source / name) for name in camp.DATASET_FILES}
    target = tmp_path / "work" / "copy"
    target.parent.mkdir()
    assert camp.copy_dataset(source, target) is False
    assert {name: _sha(target / name) for name in camp.DATASET_FILES} == before
    assert camp.copy_dataset(source, target) is True  # same checksums: kept
    assert {name: _sha(source / name) for name in camp.DATASET_FILES} == before
    assert sorted(p.name for p in target.parent.iterdir()) == ["copy"]  # no temporaries
    with pytest.raises(PipelineError, match="is not a dataset"):
        camp.copy_dataset(tmp_path / "run", tmp_path / "work" / "other")


def test_the_entry_prints_one_error_line_for_bad_input(tmp_path, capsys):
    code = camp.main(["no-phantoms", str(tmp_path / "none"), "--workdir", str(tmp_path),
                      "--variants", "fast"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and err[0].startswith("error: unknown variant 'fast'")
    # a name that would leave the workdir: one error, nothing written outside it
    work = tmp_path / "work"
    code = camp.main(["two-hands", "--workdir", str(work), "--name", "../escaped",
                      "--seeds", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "check name" in err[0]
    assert not (tmp_path / "escaped").exists()


# --------------------------------------------------------------------------- bench
@pytest.fixture(scope="module")
def bench():
    from virtualskin.pipeline.experiments.bench_pipeline import run_bench

    return run_bench("g1", samples=200, cvxpy_samples=10, repeats=1, multi_samples=150)


def test_bench_times_the_search_on_two_pushes_at_once(bench):
    from virtualskin.pipeline.experiments.bench_pipeline import MULTI_KS

    assert bench["contacts_default_k"] == 2
    assert {"contacts", "contacts_k1", "track_k1"} <= set(bench["stages_us_per_sample"])
    assert bench["pipeline_k1_us_per_sample"] > 0 and bench["pipeline_k2_over_k1"] > 0
    for k in MULTI_KS:
        multi = bench["multi"][f"k{k}"]
        assert multi["tested_share"] >= 0.5  # two pushes at once: the single fit fails
        assert multi["us_per_tested_sample"] > 0 and multi["over_locate"] > 0


def test_bench_search_runs_on_few_samples_of_a_single_push(bench):
    stages = bench["stages_us_per_sample"]
    assert stages["contacts_k1"] < 0.05 * stages["locate_closed_form"]  # K = 1: no search
    assert bench["contacts_tested_share"] < 0.05 < bench["multi"]["k2"]["tested_share"]


# --------------------------------------------------------------------------- the bars
TWO_HANDS_MEASURED = (
    "measured on seeds 401-406 with the fused variant at its defaults (docs/several-contacts.md, "
    "Measured): count right on 100 % of the plateau samples of every seed, force 1.5-3.7 % "
    "(median per matched contact), point 0.7-2.8 cm, but both links right in 9 of 12 "
    "two-contact episodes (0.75 < 0.8): seed 404 names right_shoulder_yaw_link for the right "
    "forearm in both of its episodes (ambiguous, with the forearm in its link set), seed 406 "
    "left_shoulder_yaw_link for the left forearm (confident): the forearm's parent link, as "
    "the single-contact episodes of the same seeds do")


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=TWO_HANDS_MEASURED)
def test_two_hands_meets_the_bars(g1, tmp_path_factory):
    config = camp.TwoHandsConfig(seeds=SEEDS)
    campaign = camp.run_two_hands(config, tmp_path_factory.mktemp("contacts"), print, robot=g1)
    print("\n" + camp.format_two_hands(campaign, camp.ContactsBars()))
    assert camp.check_two_hands(campaign, variant="fused") == []
