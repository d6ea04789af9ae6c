"""The hard campaign (issue 16): scenarios, pooling of evaluate's episodes and reliability, a short run.

Default tier: the kinds' scenarios, pooling over hand-built ``metrics-<label>.json``
dicts, the bars and the tables, and one short campaign (3 links, 0.6 s holds at 500 Hz,
every sensor ideal, no mismatch) through the whole chain. ``-m slow``: the bars of issue
16 on the full sweeps (every searched link, realistic sensors, 5 % mismatch; one seed,
``VSKIN_HARD_SEED``, default 201, the seed of the measurement in docs/hard-contacts.md:
give seeds nothing was tuned on to check the bars), about 5 minutes per kind on one core.
"""

from __future__ import annotations

import json
import os

import pytest

from virtualskin.data.sim.scenarios import builtin_scenario
from virtualskin.data.sim.sensors import IDEAL_SENSORS
from virtualskin.errors import PipelineError
from virtualskin.pipeline.experiments import hard

SEED = int(os.environ.get("VSKIN_HARD_SEED", "201"))
SHORT_LINKS = ("torso_link", "left_knee_link", "right_elbow_link")


# --------------------------------------------------------------------------- scenarios
def test_stand_kind_pushes_10_n_on_every_searched_link_in_turn(g1):
    scenario = hard.hard_scenario(hard.HardCampaignConfig(kind="stand")).expand(g1)
    assert [e.link for e in scenario.episodes] == list(g1.search_links)
    assert {(e.magnitude, e.direction, e.hold) for e in scenario.episodes} == {(10.0, "push",
                                                                                2.0)}
    ends = [e.end for e in scenario.episodes]
    assert all(b.start > a for a, b in zip(ends, scenario.episodes[1:], strict=False))
    assert not scenario.motion.channels


def test_motion_kind_pulls_15_n_during_the_squat_and_yaw(g1):
    scenario = hard.hard_scenario(hard.HardCampaignConfig(kind="motion")).expand(g1)
    assert len(scenario.episodes) == len(g1.search_links)
    assert {(e.magnitude, e.direction) for e in scenario.episodes} == {(15.0, "pull")}
    assert scenario.motion == builtin_scenario("dynamic").motion



def test_motion_logs_hold_four_links_each_and_cover_every_link_once(g1):
    config = hard.HardCampaignConfig(kind="motion")
    groups = hard.link_groups(config, g1)
    assert [len(g) for g in groups[:-1]] == [4] * (len(groups) - 1)
    assert [link for g in groups for link in g] == list(g1.search_links)
    scenario = hard.hard_scenario(config, groups[1]).expand(g1)
    assert [e.link for e in scenario.episodes] == list(groups[1])
    assert hard.link_groups(hard.HardCampaignConfig(kind="stand"), g1) == [
        tuple(g1.search_links)]

def test_config_options_reach_the_scenario_and_the_simulation():
    config = hard.HardCampaignConfig(links=("torso_link", "pelvis"), hold=0.5, ramp=0.2,
                                     gap=0.3, ideal_sensors=("gyro", "ft", "gyro"), rate=500.0)
    sweep = hard.hard_scenario(config).sweep
    assert sweep is not None
    assert (sweep.links, sweep.hold, sweep.ramp, sweep.gap) == (("torso_link", "pelvis"), 0.5,
                                                                0.2, 0.3)
    options = hard.simulation_options(config, 17)
    assert options.ideal_sensors == ("ft", "gyro")  # the registry's order, once each
    assert (options.seed, options.mismatch_seed, options.mismatch, options.rate) == (
        17, 17, 0.05, 500.0)
    assert config.folder == "hard-stand-ideal-ft+gyro"
    assert hard.HardCampaignConfig(kind="motion").folder == "hard-motion"


@pytest.mark.parametrize("kwargs, needle", [
    ({"kind": "sprint"}, "unknown hard campaign kind 'sprint'; kinds: stand, motion"),
    ({"ideal_sensors": ("sonar",)}, "unknown ideal sensor 'sonar'; sensors: "
                                    + ", ".join(IDEAL_SENSORS)),
    ({"seeds": ()}, "at least one seed"),
    ({"hold": -1.0}, "hold must be finite"),
])
def test_bad_config_names_the_value(kwargs, needle):
    with pytest.raises(PipelineError, match=needle.replace("(", r"\(")):
        hard.HardCampaignConfig(**kwargs)


# --------------------------------------------------------------------------- pooling
def _bins(counts: dict[int, tuple[int, int, float]]) -> list[dict]:
    """Ten bins; ``counts[k] = (events, right, mean probability)``."""
    out = []
    for k in range(10):
        n, r, p = counts.get(k, (0, 0, None))
        out.append({"low": k / 10, "high": (k + 1) / 10, "events": n, "right": r,
                    "fraction": r / n if n else None, "mean_probability": p})
    return out


def _episode(truth, link, *, ambiguous=False, link_set=None, p=0.9):
    link_set = link_set or link
    return {"truth_link": truth, "start": 0.0, "end": 1.0, "link": link, "link_set": link_set,
            "probability": p, "right_strict": link == truth and not ambiguous,
            "right_set": truth in link_set.split(";"), "ambiguous": ambiguous}


def _metrics(rows, bins, point, force, plateau, accuracy):
    n = len(rows)
    return {"episodes": {"count": n, "strict": sum(r["right_strict"] for r in rows) / n,
                         "set": sum(r["right_set"] for r in rows) / n,
                         "ambiguous_share": sum(r["ambiguous"] for r in rows) / n,
                         "per_episode": rows},
            "reliability": bins, "point_err_median_m": point, "force_rel_err_median": force,
            "plateau_samples": plateau, "link_accuracy": accuracy}


@pytest.fixture()
def two_seeds():
    a = _metrics([_episode("torso_link", "torso_link"),
                  _episode("left_knee_link", "left_hip_yaw_link", p=0.55),
                  _episode("pelvis", "pelvis", ambiguous=True, link_set="pelvis;torso_link",
                           p=0.6)],
                 _bins({9: (2, 2, 0.95), 5: (1, 0, 0.55)}), 0.02, 0.06, 300, 0.7)
    b = _metrics([_episode("torso_link", "torso_link"),
                  _episode("left_knee_link", "left_knee_link"),
                  _episode("pelvis", "pelvis")],
                 _bins({9: (3, 3, 0.91), 6: (1, 1, 0.65)}), 0.06, 0.10, 100, 0.9)
    return {1: a, 2: b}


def test_pooling_counts_evaluates_episodes_per_link_and_sums_the_bins(two_seeds):
    v = hard.pool_variant(two_seeds)
    assert v.episodes == 6
    assert v.strict == pytest.approx(4 / 6)
    assert v.set == pytest.approx(5 / 6)
    assert v.ambiguous_share == pytest.approx(1 / 6)
    assert v.majority == pytest.approx(5 / 6)  # the ambiguous pelvis counts here
    assert v.per_link == {"torso_link": {"right": 2, "total": 2, "strict": 1.0},
                          "left_knee_link": {"right": 1, "total": 2, "strict": 0.5},
                          "pelvis": {"right": 1, "total": 2, "strict": 0.5}}
    assert v.plateau_right == pytest.approx((300 * 0.7 + 100 * 0.9) / 400)
    assert v.point_err_median_m == pytest.approx(0.04)  # median of the per-seed medians
    assert v.force_rel_err_median == pytest.approx(0.08)
    top = v.reliability[9]
    assert (top["events"], top["right"]) == (5, 5)
    assert top["mean_probability"] == pytest.approx((2 * 0.95 + 3 * 0.91) / 5)
    assert v.reliability[5]["fraction"] == 0.0 and v.reliability[6]["fraction"] == 1.0
    assert v.reliability[0] == {"low": 0.0, "high": 0.1, "events": 0, "right": 0,
                                "fraction": None, "mean_probability": None}
    assert [r["seed"] for r in v.rows] == [1, 1, 1, 2, 2, 2]


def test_metrics_without_episodes_are_refused(two_seeds):
    del two_seeds[2]["episodes"]
    with pytest.raises(PipelineError, match="seed 2 have no 'episodes'"):
        hard.pool_variant(two_seeds)


def test_bars_and_tables(two_seeds):
    config = hard.HardCampaignConfig(seeds=(1, 2))
    runs = [hard.HardRun(seed=s, dataset="", reused=False, fell=s == 2, seconds=1.0)
            for s in (1, 2)]
    campaign = hard.HardCampaign(config, runs, {"dynamic": hard.pool_variant(two_seeds)})
    misses = hard.check_hard(campaign)
    assert any("episode strict accuracy" in m for m in misses)
    assert any("median point error" in m for m in misses)  # 4 cm
    assert any("fell: seeds 2" in m for m in misses)
    assert not any("force" in m for m in misses)  # 8 %
    text = hard.format_hard(campaign, hard.HardBars())
    assert "| dynamic | 4 / 6 (66.7 %) | 83.3 % | 16.7 % | 83.3 % | 0.75 | 4 cm | 8 % |" in text
    assert "| left_knee_link | 1 / 2 |" in text
    assert "| [0.9, 1.0] | 5 | 5 | 1 | 0.93 |" in text
    assert "Bars (dynamic): MISSED" in text
    json.dumps(campaign.to_dict())


# --------------------------------------------------------------------------- a short run
@pytest.fixture(scope="module")
def short(g1, tmp_path_factory):
    config = hard.HardCampaignConfig(kind="stand", seeds=(5,), ideal_sensors=tuple(IDEAL_SENSORS),
                                     mismatch=0.0, links=SHORT_LINKS, hold=0.6, ramp=0.3,
                                     gap=0.8, rate=500.0)
    workdir = tmp_path_factory.mktemp("hard")
    lines: list[str] = []
    return workdir, config, hard.run_hard_campaign(config, workdir, lines.append, robot=g1), lines


def test_short_campaign_structure_and_ideal_sensors_get_the_links_right(short):
    workdir, config, campaign, lines = short
    v = campaign.variants["dynamic"]
    assert v.episodes == len(SHORT_LINKS)
    assert v.per_link == {link: {"right": 1, "total": 1, "strict": 1.0} for link in SHORT_LINKS}
    assert v.strict == 1.0 and v.set == 1.0
    assert v.point_err_median_m is not None and v.point_err_median_m < 0.02
    assert v.force_rel_err_median is not None and v.force_rel_err_median < 0.05
    assert len(v.reliability) == 10
    assert sum(b["events"] for b in v.reliability) + sum(
        int(r.metrics["dynamic"]["unrated_events"]) for r in campaign.runs) >= len(SHORT_LINKS)
    (run,) = campaign.runs
    assert not run.reused and not run.fell and run.seed == 5
    saved = json.loads((workdir / config.folder / hard.CAMPAIGN_FILE).read_text())
    assert saved["variants"]["dynamic"]["per_link"]["torso_link"]["right"] == 1
    assert saved["config"]["ideal_sensors"] == list(IDEAL_SENSORS)
    assert len(lines) == 1 and "episodes 3/3" in lines[0]
    assert "| torso_link | 1 / 1 |" in hard.format_hard(campaign)


def test_short_campaign_reuses_its_log(g1, short):
    workdir, config, campaign, _ = short
    again = hard.run_hard_campaign(config, workdir, robot=g1)
    assert again.runs[0].reused
    assert again.variants["dynamic"].rows == campaign.variants["dynamic"].rows


# --------------------------------------------------------------------------- the bars
MEASURED = ("measured with the fused variant at its defaults (docs/hard-contacts.md, held-out "
            "seeds): stand 44/56 episodes right strict (0.79; majority link 54/56), point 2.0 "
            "cm, force 2.0 %; motion 22/28 strict (0.79; majority 24/28), 2.2 cm, 5.4 %: the "
            "strict episode bar (0.9) misses on both kinds, point and force hold")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["stand", "motion"])
@pytest.mark.xfail(strict=True, reason=MEASURED)
def test_hard_campaign_meets_the_bars(g1, tmp_path_factory, kind):
    config = hard.HardCampaignConfig(kind=kind, seeds=(SEED,), variants=("fused",))
    campaign = hard.run_hard_campaign(config, tmp_path_factory.mktemp("hard"), print, robot=g1)
    print("\n" + hard.format_hard(campaign, hard.HardBars()))
    assert hard.check_hard(campaign, variant="fused") == []
