"""Payloads that come and go: the joint fit with presence, the log's own baseline, refusals, CLI."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest

from tests.pipeline.identify.synthetic_payload import (
    BACKPACK,
    excitation_series,
    inject_payload,
    payload_force,
)
from virtualskin.errors import PipelineError
from virtualskin.models.inertia import Payload
from virtualskin.pipeline import identify as ident
from virtualskin.pipeline.identify.detect import Detection, Segment
from virtualskin.pipeline.identify.identification import RefusedError
from virtualskin.pipeline.identify.segments import (
    identify_segment,
    identify_segments,
    posture_corrected,
    segment_window,
)

ATTACH, DETACH = 5.0, 11.0
DURATION, RATE = 16.0, 50.0  # [s], [Hz]: cheap, and the segment's steady part (4.8 s) ≥ min_duration_s
CANDIDATES = ("torso_link", "pelvis", "waist_roll_link", "left_wrist_yaw_link")
# The robot's own model error: the model is 0.8 kg lighter than the robot on the torso.
MODEL_ERROR = Payload("torso_link", 0.8, (0.03, 0.0, 0.15), (0.01, 0.01, 0.005, 0.0, 0.0, 0.0))


def _with_base_constants(series):
    """The series with a constant unknown on each base row as nuisance columns (the synthetic
    residual's base-row offsets; on a real log the F/T and accelerometer bias columns)."""
    n, nv = series.residual.shape
    columns = np.zeros((n, nv, 6))
    for k in range(6):
        columns[:, k, k] = 1.0
    return series._replace(nuisance=columns, nuisance_names=tuple(f"base.c{k}" for k in range(6)))


@pytest.fixture(scope="module")
def base(g1):
    """The G1's base inertial parameters (the posture model's columns), computed once."""
    from virtualskin.pipeline.stages.posture import BaseParameters

    return BaseParameters.of(g1)


def _errors(payload, truth):
    mass = abs(payload.mass / truth.mass - 1.0)
    com = float(np.linalg.norm(np.array(payload.com) - np.array(truth.com)))
    inertia = np.abs(np.array(payload.inertia[:3]) / np.array(truth.inertia[:3]) - 1.0)
    return mass, com, inertia


@pytest.fixture(scope="module")
def comes_and_goes(g1):
    """16 s of motion, the backpack on from 5 to 11 s (0.5 s ramps), small noise, offsets."""
    series = excitation_series(g1, seed=0, duration=DURATION, rate_hz=RATE,
                               noise_std=(0.01, 0.003, 0.002))
    return _with_base_constants(inject_payload(g1, series, BACKPACK, ATTACH, DETACH))


def test_presence_recovers_a_payload_that_comes_and_goes(g1, comes_and_goes):
    """Known answer: with presence 1 on the segment (0 elsewhere) and the ramps masked out,
    the joint fit recovers the injected π and selects its link; fitted as if present
    everywhere (today's model) the same data give a wrong payload."""
    s = comes_and_goes
    presence = ((s.t >= ATTACH) & (s.t <= DETACH)).astype(float)
    mask = (np.abs(s.t - ATTACH) > 0.6) & (np.abs(s.t - DETACH) > 0.6)
    params = ident.IdentifyParams(candidate_links=CANDIDATES, bootstrap=0)
    result = ident.identify_payload(g1, s.t, s.q, s.v, s.a, s.residual, params, nuisance=s.nuisance,
                                    nuisance_names=s.nuisance_names, presence=presence, sample_mask=mask)
    assert result.payload.link == "torso_link"
    mass, com, inertia = _errors(result.payload, BACKPACK)
    assert mass < 1e-3 and com < 1e-3 and np.all(inertia < 0.02), (mass, com, inertia)
    assert result.explained_share > 0.999
    assert result.n_samples_fit < len(s.t)  # the ramps are out
    everywhere = ident.identify_payload(g1, s.t, s.q, s.v, s.a, s.residual,
                                        ident.IdentifyParams(link="torso_link", bootstrap=0),
                                        nuisance=s.nuisance, nuisance_names=s.nuisance_names)
    assert abs(everywhere.payload.mass / BACKPACK.mass - 1.0) > 0.2


def test_presence_and_mask_are_checked(g1, comes_and_goes):
    s = comes_and_goes
    params = ident.IdentifyParams(link="torso_link", bootstrap=0)
    with pytest.raises(PipelineError, match="presence"):
        ident.identify_once(g1, s.t, s.q, s.v, s.a, s.residual, params, presence=np.full(len(s.t), 2.0))
    with pytest.raises(PipelineError, match="sample_mask"):
        ident.identify_once(g1, s.t, s.q, s.v, s.a, s.residual, params, sample_mask=np.ones(3, dtype=bool))
    # A mask that leaves too little: refused as too short, with the masked duration.
    few = s.t < 3.0  # 3 s < min_duration_s
    with pytest.raises(RefusedError, match="too short"):
        ident.identify_once(g1, s.t, s.q, s.v, s.a, s.residual, params, sample_mask=few)


def test_posture_correction_removes_the_robots_own_model_error(g1, base):
    """Independent truth: a rigid-body error of the torso in the residual everywhere; fitted on
    the free stretches alone, the posture model predicts it inside the segment (≥ 95 % of its
    energy on the base rows removed there), and the payload's force stays."""
    clean = excitation_series(g1, seed=1, duration=DURATION, rate_hz=RATE, noise_std=(0.0, 0.0, 0.0),
                              offset_std=0.0)
    error = -payload_force(g1, clean, MODEL_ERROR)
    series = clean._replace(residual=clean.residual + error)
    loaded = inject_payload(g1, series, BACKPACK, ATTACH, DETACH)
    free = (loaded.t < ATTACH - 0.6) | (loaded.t > DETACH + 0.6)
    corrected, bias = posture_corrected(g1, loaded, free, base)
    inside = (loaded.t > ATTACH + 0.6) & (loaded.t < DETACH - 0.6)
    payload_only = inject_payload(g1, clean, BACKPACK, ATTACH, DETACH).residual
    left = corrected.residual - payload_only - bias.offset
    removed = 1.0 - np.sum(left[inside, :6] ** 2) / np.sum(error[inside, :6] ** 2)
    assert removed > 0.95, removed


def test_segments_are_found_and_identified_against_the_logs_own_baseline(g1, base):
    """End to end on a series: detection, posture correction on the free stretches, joint fit:
    the times, the link and the mass of the injected backpack, despite the model error."""
    series = excitation_series(g1, seed=1, duration=DURATION, rate_hz=RATE,
                               noise_std=(0.05, 0.015, 0.01), model_error=[(MODEL_ERROR, 1.0)])
    series = _with_base_constants(inject_payload(g1, series, BACKPACK, ATTACH, DETACH))
    run = identify_segments(g1, series, ident.IdentifyParams(link="torso_link", method="wls", bootstrap=0),
                            base=base)
    assert run.posture is not None and len(run.segments) == 1
    item = run.segments[0]
    assert item.refusal is None and item.identification is not None
    assert abs(item.segment.start - ATTACH) < 0.1 and abs(item.segment.end - DETACH) < 0.1
    mass, com, _ = _errors(item.identification.payload, BACKPACK)
    assert item.identification.payload.link == "torso_link"
    assert mass < 0.005 and com < 0.015, (mass, com)
    assert item.explained_share > 0.99
    assert run.strongest() is item


def _detection(t, segments):
    free = np.ones(len(t), dtype=bool)
    for seg in segments:
        free &= (t < seg.start - 0.6) | (t > seg.end + 0.6)
    return Detection(tuple(segments), free, ())


def _segment(t, start, end, changes=()):
    i0, i1 = (int(np.searchsorted(t, x)) for x in (start + 0.6, end - 0.6))
    return Segment(start, end, i0, i1, False, False, 29.4, tuple(changes))


def test_segment_window_spans_the_neighbouring_free_stretches():
    t = np.arange(0.0, 30.0, 0.01)
    segs = [_segment(t, 5.0, 10.0), _segment(t, 18.0, 24.0)]
    window, presence, mask = segment_window(_detection(t, segs), 1, t)
    tw = t[window]
    assert tw[0] == pytest.approx(10.0, abs=0.011) and tw[-1] == pytest.approx(t[-1])
    assert np.all(presence[(tw > 18.0) & (tw < 24.0)] == 1.0) and np.all(presence[tw < 17.99] == 0.0)
    assert not np.any(mask[(tw > 17.5) & (tw < 18.5)])  # the transition is out
    assert np.all(mask[(tw > 19.0) & (tw < 23.0)]) and np.all(mask[(tw > 11.0) & (tw < 17.0)])


def test_overlapping_short_and_ill_conditioned_segments_are_refused(g1, comes_and_goes):
    s = comes_and_goes
    params = ident.IdentifyParams(link="torso_link", bootstrap=0)
    overlap = _detection(s.t, [_segment(s.t, ATTACH, DETACH, changes=(8.5,))])
    item = identify_segment(g1, s, overlap, 0, params)
    assert item.identification is None and "8.50" in item.refusal and "overlap" in item.refusal
    assert "5.00–11.00 s" in item.refusal
    short = _detection(s.t, [_segment(s.t, 6.0, 8.5)])
    item = identify_segment(g1, s, short, 0, params)
    assert item.identification is None and "shorter than the 4 s" in item.refusal
    strict = ident.IdentifyParams(link="torso_link", bootstrap=0, max_condition=1.2)
    item = identify_segment(g1, s, _detection(s.t, [_segment(s.t, ATTACH, DETACH)]), 0, strict)
    assert item.identification is None and item.condition_number > 1.2
    assert "condition number" in item.refusal and "Motion that would help" in item.refusal
    assert "\n" not in item.refusal


def test_the_links_own_parameter_error_is_fitted_with_the_payload(g1):
    """Known answer: the torso's own model error (0.8 kg, everywhere) and the backpack (on the
    segment) on the same link, no posture correction: with the link's own parameters as
    constant unknowns the joint fit returns the backpack and the model error apart; without
    them the free stretches' unexplained error is read into the payload."""
    series = excitation_series(g1, seed=1, duration=DURATION, rate_hz=RATE,
                               noise_std=(0.01, 0.003, 0.002), model_error=[(MODEL_ERROR, 1.0)])
    s = _with_base_constants(inject_payload(g1, series, BACKPACK, ATTACH, DETACH))
    detection = _detection(s.t, [_segment(s.t, ATTACH, DETACH)])
    params = ident.IdentifyParams(link="torso_link", method="wls", bootstrap=0)
    joint = identify_segment(g1, s, detection, 0, params)
    mass, com, inertia = _errors(joint.identification.payload, BACKPACK)
    assert mass < 0.005 and com < 0.002 and np.all(inertia < 0.05), (mass, com, inertia)
    own = joint.identification.biases
    assert abs(abs(own["own.torso_link.m"]) - MODEL_ERROR.mass) < 0.02, own["own.torso_link.m"]
    alone = identify_segment(g1, s, detection, 0, params, own_link=False)
    mass_alone, com_alone, _ = _errors(alone.identification.payload, BACKPACK)
    assert mass_alone > 10 * mass or com_alone > 10 * com, (mass_alone, com_alone, mass, com)


def _invoke(*args):
    from click.testing import CliRunner

    from virtualskin.cli import main

    return CliRunner().invoke(main, ["identify", *[str(a) for a in args]])


@pytest.fixture(scope="module")
def held_still(g1, tmp_path_factory):
    """A robot standing still for 12 s with a 3 kg load pressing down on the torso from 3 to
    9 s (exact synthetic sensors): a segment, but no motion to identify it from."""
    from virtualskin.pipeline.experiments.synthetic_dataset import (
        Push,
        standing_configuration,
        static_push_dataset,
        write_dataset,
    )

    load = Push("torso_link", np.zeros(3), np.array([0.0, 0.0, -29.4]), 3.0, 9.0, ramp=0.5)
    frame = static_push_dataset(g1, [load], standing_configuration(g1, seed=2), duration=12.0,
                                rate_hz=50.0, noise_tau_nm=0.05, noise_ft=(0.5, 0.05))
    return write_dataset(tmp_path_factory.mktemp("held") / "ds", frame, g1)


def test_cli_detect_refuses_with_one_error_line_when_no_segment_can_be_identified(held_still, tmp_path):
    out = tmp_path / "payload.toml"
    result = _invoke(held_still, "--detect", "--link", "torso_link", "--method", "ols", "-o", out)
    assert result.exit_code == 1, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert "no payload segment could be identified" in lines[0] and "no motion" in lines[0]
    # The segment is named by the load's ramp midpoints (0.5 s ramps from 3 s and to 9 s).
    start, end = (float(x) for x in re.search(r"segment ([\d.]+)–([\d.]+) s", lines[0]).groups())
    assert abs(start - 3.25) < 0.1 and abs(end - 8.75) < 0.1
    assert not out.exists()


def test_cli_detect_with_baseline_is_an_error(held_still, tmp_path):
    result = _invoke(held_still, "--detect", "--baseline", held_still, "-o", tmp_path / "p.toml")
    assert result.exit_code != 0 and "--baseline" in result.output + result.stderr


# --------------------------------------------------------------------------- simulated (slow)
def _simulated(g1, directory, scenario_name, **options):
    """simulate SCENARIO (realistic noise) → convert: the dataset folder and the scenario."""
    from virtualskin.data.convert import convert_log
    from virtualskin.data.sim.run import SimulationOptions, simulate
    from virtualskin.data.sim.scenarios import builtin_scenario

    scenario = builtin_scenario(scenario_name)
    simulate(g1, scenario, directory / f"{scenario_name}.mcap",
             SimulationOptions(noise="realistic", **options))
    convert_log(directory / f"{scenario_name}.mcap", g1, directory / scenario_name)
    return directory / scenario_name, scenario


def _check_detected(doc, max_mass, max_com):
    """Times within 0.2 s of the truth's, the right link, mass and CoM bounds, LMI consistent."""
    truth = doc["truth"]
    assert doc["link"] == truth["link"]
    (seg,) = doc["segments"]
    assert abs(seg["start"] - truth["attach"]) <= 0.2 and abs(seg["end"] - truth["detach"]) <= 0.2
    assert abs(doc["mass"] / truth["mass"] - 1.0) <= max_mass
    assert np.linalg.norm(np.array(doc["com"]) - np.array(truth["com"])) <= max_com
    assert doc["min_eig_pseudo_inertia"] >= -1e-7


@pytest.fixture(scope="module")
def pickup_document(g1, tmp_path_factory):
    """vskin simulate pickup --noise realistic --mismatch 0.05 --seed 3 --mismatch-seed 2 (84 s,
    25 s windows) → convert → vskin identify --detect: the payload.toml."""
    directory = tmp_path_factory.mktemp("pickup")
    dataset, _ = _simulated(g1, directory, "pickup", mismatch=0.05, mismatch_seed=2, seed=3)
    out = directory / "payload.toml"
    result = _invoke(dataset, "--detect", "-o", out)
    assert result.exit_code == 0, (result.output, result.exception)
    return tomllib.loads(out.read_text())


@pytest.mark.slow
def test_simulated_pickup_with_mismatch_and_no_second_log(pickup_document):
    """The issue's bounds on pickup: times 0.2 s, link, mass 2 %, CoM 1 cm, LMI."""
    _check_detected(pickup_document, 0.02, 0.01)


@pytest.mark.slow
def test_simulated_pickup_inertia_about_the_com(pickup_document):
    """The issue's inertia bound on pickup: about the CoM, diagonal, ≤ 15 %."""
    doc = pickup_document
    inertia = np.abs(np.array(doc["inertia"][:3]) / np.array(doc["truth"]["inertia"][:3]) - 1.0)
    assert np.all(inertia <= 0.15), inertia


@pytest.mark.slow
def test_simulated_wrist_tool(g1, tmp_path):
    """vskin simulate tool --noise realistic --mismatch 0.05 → identify --detect: mass 3 %, CoM
    1.5 cm, the wrist link, the times within 0.2 s."""
    dataset, _ = _simulated(g1, tmp_path, "tool", mismatch=0.05)
    out = tmp_path / "payload.toml"
    result = _invoke(dataset, "--detect", "-o", out)
    assert result.exit_code == 0, (result.output, result.exception)
    _check_detected(tomllib.loads(out.read_text()), 0.03, 0.015)
