"""``vskin bench``'s measurements: per-sample time of each stage of the default pipeline on a robot.

All numbers come from the same process, on the same synthetic samples (a static push,
``synthetic_dataset.static_push_dataset``, 500 Hz, with the datasheet white noise of the
joint torque and foot F/T sensors, so that the noise model, the residual test of
``contacts`` and ``locate``'s weights see what they see on a log): each stage function is
timed as the pipeline calls it (no cache, no file I/O), in pipeline order, with the run's frame
terms (``dynamics.StateTerms``) handed to ``accel``, ``wrench`` and ``locate``, so the
kinematics they share count once, as in ``estimate`` when the stages run in one process
(when ``accel`` comes from the disk cache, ``locate`` pays its own Jacobian loop). The
floor and the cvxpy baseline come from ``bench_dynamics`` on the same configurations.
Times are µs per sample, wall-clock (``time.perf_counter``) and CPU
(``time.process_time``, all threads: the RNEA of ``wrench`` runs on the estimator model's
threads), after one warm-up run of everything on a few samples (the multi-contact search: none, its
first run counts), best of ``repeats`` interleaved runs.

The ``contacts`` stage runs in the pipeline at its default (``max_contacts`` 2), as in
``estimate``; the same samples are also run through ``contacts`` and ``track`` with
``max_contacts = 1`` forced (the stages before ``contacts`` do not depend on it), so
``pipeline_k2_over_k1`` tells whether the default path pays for the multi-contact search
on a single push (it should not: the search runs only on samples whose single fit fails
its residual test, ``contacts_tested_share``). The multi-contact search itself is timed on
a second synthetic log, two overlapping pushes (both forearms: ``_noisy_pushes``), with
K = 2 and K = 3, per tested sample, against ``locate``'s single-contact time per sample on
the same log (its kinematics and closed form).

Besides the stages, and not in the total: the run's frame terms alone (the Pinocchio loop,
with the mass matrix, that ``accel`` computes first: ``frame_terms_us_per_sample``),
``locate``'s numpy reference path on the same inputs (``locate_fast_over_reference``), the
warm-up's wall time (``warm_up_s``: the compiled kernels' first calls, a load from numba's
disk cache or a compile), and the shares of samples ``locate`` locates (|F| ≥ its
``min_force``) and that ``track`` can use (≥ its off threshold), over all samples and over
the quiet ones (outside the push).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel


def _timed(function: Callable[[], Any]) -> tuple[Any, tuple[float, float]]:
    """``function()`` and its (wall-clock, CPU) duration [s]."""
    start, start_cpu = time.perf_counter(), time.process_time()
    value = function()
    return value, (time.perf_counter() - start, time.process_time() - start_cpu)


MULTI_KS = (2, 3)
"""The numbers of contacts K whose search is timed on the two-push log."""


def run_bench(robot_name: str = "g1", samples: int = 2000, cvxpy_samples: int = 200,
              repeats: int = 10, log: Callable[[str], None] | None = None,
              multi_samples: int = 500) -> dict[str, Any]:
    """Measure the pipeline (µs/sample per stage and in total), the floor and the solvers.

    Each of the pipeline, the floor and the numpy solve is run ``repeats`` times,
    interleaved, and the best run is kept (the usual defence against a loaded machine);
    ``pipeline_us_per_sample`` is the best total run, not the sum of per-stage bests. The
    ``*_cpu_*`` entries are the same in CPU time (robust to other processes' load).
    ``multi_samples``: the samples of the two-push log (``multi``: the search's time per
    tested sample for each K of ``MULTI_KS``, and its ratio to ``locate``'s per sample).
    """
    from virtualskin.pipeline import dynamics

    with dynamics.blas_threads():  # as ``estimate`` runs
        return _run_bench(robot_name, samples, cvxpy_samples, repeats, log, multi_samples)


def _noisy_pushes(robot: RobotModel, pushes: list[Any], q0: Any, duration: float,
                  rate: float) -> Any:
    """The signals of every push of ``pushes`` at once on a still robot, with the datasheet
    white noise of the joint torque and foot F/T sensors (``data.sim.sensors.REALISTIC``):
    a still robot's torques and foot wrenches are linear in the external forces, so each
    push's exact frame less the exact frame without a push is added to a noisy frame
    without a push (the truth force summed; the truth point and link the first push's)."""
    from virtualskin.data.sim.sensors import REALISTIC
    from virtualskin.pipeline.experiments import synthetic_dataset as syn

    def of(chosen: list[Any], **noise: Any) -> Any:
        return syn.static_push_dataset(robot, chosen, q0, duration=duration, rate_hz=rate,
                                       **noise)

    base = of([])
    noisy = of([], noise_tau_nm=REALISTIC.joint_torque,
               noise_ft=(REALISTIC.ft_force[0], REALISTIC.ft_torque[0]), seed=7)
    frames = [of([push]) for push in pushes]
    out = frames[0].copy()
    columns = [c for c in out.columns
               if c.startswith(("tau.", "ft.")) or c in ("truth.fx", "truth.fy", "truth.fz")]
    exact = base[columns].to_numpy()
    out[columns] = noisy[columns].to_numpy() + sum(f[columns].to_numpy() - exact
                                                   for f in frames)
    return out


def _run_bench(robot_name: str, samples: int, cvxpy_samples: int, repeats: int,
               log: Callable[[str], None] | None, multi_samples: int) -> dict[str, Any]:
    from virtualskin.models.robot import RobotModel
    from virtualskin.pipeline import dynamics
    from virtualskin.pipeline.estimate import EstimateParams
    from virtualskin.pipeline.experiments import bench_dynamics
    from virtualskin.pipeline.experiments import synthetic_dataset as syn
    from virtualskin.pipeline.stages import accel, state, track, wrench
    from virtualskin.pipeline.stages import locate as loc
    from virtualskin.pipeline.stages.registry import STAGES, StageContext

    say = log or (lambda line: None)
    robot = RobotModel.load(robot_name)
    _ = robot.geometry  # built once per robot, not a per-sample cost
    rate = 500.0
    q0 = syn.standing_configuration(robot, seed=1)
    link = "left_elbow_link" if "left_elbow_link" in robot.search_links else robot.search_links[-1]
    duration = samples / rate
    # the push covers most samples: locate skips samples without force, so a short push
    # would flatter it
    push = syn.inward_push(robot, link, q0, 30.0, start=0.05 * duration,
                           end=0.95 * duration, seed=2, ramp=0.05)
    say(f"bench: {samples} synthetic samples on {robot.name}")
    frame = _noisy_pushes(robot, [push], q0, duration, rate)
    tare = 0.04 * duration

    est = dynamics.estimator_model(robot)  # once per estimator run, as in ``estimate``
    estimate_params = EstimateParams()  # the defaults: what ``contacts`` reads of locate's
    default_k = estimate_params.contacts.max_contacts

    def contacts_stage(context: Any, k: int) -> Any:
        """The registry's ``contacts`` run function, as ``estimate`` calls it."""
        params = replace(estimate_params.contacts, max_contacts=k)
        return STAGES["contacts"].run(context, params)

    def pipeline(df: Any) -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        signals, out["signals"] = _timed(lambda: dynamics.signals_from_frame(robot, df))
        st, out["state"] = _timed(lambda: state.run_state(robot, signals, state.StateParams()))
        terms = dynamics.StateTerms(est, st.q, st.v)  # the run's frame terms, computed lazily
        # their own time, part of accel's (with the mass matrix, as accel asks): apart, on
        # terms the pipeline does not use, so not in the total
        frame_runs.append(_timed(lambda: dynamics.StateTerms(est, st.q, st.v).frames(
            with_mass=True))[1][0])
        ac, out["accel"] = _timed(lambda: accel.run_accel(robot, signals, st,
                                                          accel.AccelParams(), terms))
        wr, out["wrench"] = _timed(lambda: wrench.run_wrench(
            robot, signals, st, ac, wrench.WrenchParams(tare_s=tare), terms))
        links = loc.searched_links(robot, loc.LocateParams())
        kin, out["locate_kinematics"] = _timed(lambda: loc.kinematics(robot, st.q, links,
                                                                      terms))
        geometries = [robot.geometry[name] for name in links]
        located, out["locate_closed_form"] = _timed(lambda: loc.locate_samples(
            kin, wr.delta_E, wr.force_world, geometries, loc.LocateParams(), links,
            noise=wr.noise(), threads=est.threads))  # as run_locate
        reference_runs.append(_timed(lambda: loc.locate_samples(
            kin, wr.delta_E, wr.force_world, geometries, loc.LocateParams(), links,
            noise=wr.noise(), reference=True))[1][0])
        magnitudes.append(np.linalg.norm(wr.force_world, axis=1))
        context = StageContext(robot, signals, {"state": st, "wrench": wr, "locate": located},
                               terms, lambda line: None, estimate_params)
        found, out["contacts"] = _timed(lambda: contacts_stage(context, default_k))
        tested.append(float(np.mean(found.tested)))
        _, out["track"] = _timed(lambda: track.run_track(signals.t, wr.force_world, located,
                                                         track.TrackParams(), contacts=found))
        single, out["contacts_k1"] = _timed(lambda: contacts_stage(context, 1))
        _, out["track_k1"] = _timed(lambda: track.run_track(signals.t, wr.force_world, located,
                                                            track.TrackParams(),
                                                            contacts=single))
        return out

    def upstream(df: Any, tare_s: float) -> tuple[StageContext, float]:
        """The stages before ``contacts`` on ``df`` (untimed; the wrench tared over its first
        ``tare_s`` [s]) and locate's time [s]."""
        signals = dynamics.signals_from_frame(robot, df)
        st = state.run_state(robot, signals, state.StateParams())
        terms = dynamics.StateTerms(est, st.q, st.v)
        ac = accel.run_accel(robot, signals, st, accel.AccelParams(), terms)
        wr = wrench.run_wrench(robot, signals, st, ac, wrench.WrenchParams(tare_s=tare_s),
                               terms)
        links = loc.searched_links(robot, loc.LocateParams())
        geometries = [robot.geometry[name] for name in links]
        start = time.perf_counter()
        kin = loc.kinematics(robot, st.q, links, terms)
        located = loc.locate_samples(kin, wr.delta_E, wr.force_world, geometries,
                                     loc.LocateParams(), links, noise=wr.noise(),
                                     threads=est.threads)
        seconds = time.perf_counter() - start
        return StageContext(robot, signals, {"state": st, "wrench": wr, "locate": located},
                            terms, lambda line: None, estimate_params), seconds

    # the multi-contact log: both forearms pushed at once over most of it
    multi_duration = multi_samples / rate
    pushes = [syn.inward_push(robot, name, q0, 20.0, start=0.05 * multi_duration,
                              end=0.95 * multi_duration, seed=3 + j, ramp=0.05)
              for j, name in enumerate(_two_links(robot))]
    say(f"bench: {multi_samples} synthetic samples of two pushes at once "
        f"({' + '.join(p.link for p in pushes)})")
    two = _noisy_pushes(robot, pushes, q0, multi_duration, rate)
    multi_tare = 0.04 * multi_duration  # before the pushes start
    tested: list[float] = []
    reference_runs: list[float] = []  # locate's numpy reference path [s], not in the total
    frame_runs: list[float] = []  # the frame terms with the mass matrix [s], not in the total
    magnitudes: list[Any] = []  # the wrench stage's |F| [N] per run

    say("bench: warm-up")
    # the first call of each compiled kernel loads it from numba's disk cache (or compiles it)
    _, (first_call_s, _) = _timed(lambda: pipeline(frame.iloc[:400].reset_index(drop=True)))
    multi_tested: dict[int, int] = {}  # the search's own warm-up is its first timed run
    q = np.tile(q0, (samples, 1))  # the configuration of every pipeline sample
    v = np.zeros((samples, robot.nv))
    bench_dynamics.floor_times(robot, q, v, 100)
    bench_dynamics.accel_numpy_us_per_sample(robot, q, v, 100)
    runs: list[dict[str, tuple[float, float]]] = []
    floors: list[tuple[float, float]] = []
    numpy_solves: list[float] = []
    locate_runs: list[float] = []
    search_runs: dict[int, list[float]] = {k: [] for k in MULTI_KS}
    tested.clear()
    reference_runs.clear()
    frame_runs.clear()
    for k in range(repeats):  # interleaved, so that load changes hit every measurement alike
        say(f"bench: run {k + 1}/{repeats}: pipeline stages, floor, numpy solve, "
            "multi-contact search")
        runs.append(pipeline(frame))
        floors.append(bench_dynamics.floor_times(robot, q, v, samples))
        numpy_solves.append(bench_dynamics.accel_numpy_us_per_sample(robot, q, v, samples))
        multi_context, locate_s = upstream(two, multi_tare)
        locate_runs.append(locate_s)
        for contacts_k in MULTI_KS:
            found, (wall, _) = _timed(partial(contacts_stage, multi_context, contacts_k))
            search_runs[contacts_k].append(wall)
            multi_tested[contacts_k] = int(np.sum(found.tested))
    per_sample = 1e6 / samples
    magnitude = magnitudes[-1]
    pushed = push.profile(frame["t"].to_numpy()) > 0
    locate_reference = min(reference_runs) * per_sample
    single_path = ("contacts_k1", "track_k1")
    default_path = ("contacts", "track")
    stages = {name: min(run[name][0] for run in runs) * per_sample for name in runs[0]}
    stages_cpu = {name: min(run[name][1] for run in runs) * per_sample for name in runs[0]}

    def best_total(skip: tuple[str, ...], index: int) -> float:
        return min(sum(value[index] for name, value in run.items() if name not in skip)
                   for run in runs) * per_sample

    total, total_cpu = best_total(single_path, 0), best_total(single_path, 1)
    total_k1, total_k1_cpu = best_total(default_path, 0), best_total(default_path, 1)
    locate_us = min(locate_runs) * 1e6 / multi_samples
    multi: dict[str, Any] = {"samples": multi_samples, "links": [p.link for p in pushes],
                             "locate_us_per_sample": locate_us}
    for contacts_k in MULTI_KS:
        n_tested = multi_tested[contacts_k]
        search = (min(search_runs[contacts_k]) * 1e6 / n_tested) if n_tested else None
        multi[f"k{contacts_k}"] = {
            "tested": n_tested, "tested_share": n_tested / multi_samples,
            "us_per_tested_sample": search,
            "over_locate": search / locate_us if search is not None else None}
    floor = min(wall for wall, _ in floors)
    floor_cpu = min(cpu for _, cpu in floors)
    numpy_solve = min(numpy_solves)
    say("bench: cvxpy + Clarabel per sample (compiled once)")
    cvxpy_solve = bench_dynamics.accel_cvxpy_us_per_sample(robot, q, v, cvxpy_samples)
    return {
        "robot": robot.name,
        "samples": samples,
        "cvxpy_samples": cvxpy_samples,
        "repeats": repeats,
        "searched_links": len(robot.search_links),
        "located_share": float(np.mean(pushed)),
        "located_share_min_force": float(np.mean(magnitude >= loc.LocateParams().min_force)),
        "located_share_track_off": float(np.mean(magnitude >= track.TrackParams()
                                                 .off_threshold_n)),
        "quiet_located_share_min_force": float(np.mean(
            magnitude[~pushed] >= loc.LocateParams().min_force)),
        "quiet_located_share_track_off": float(np.mean(
            magnitude[~pushed] >= track.TrackParams().off_threshold_n)),
        "locate_reference_us_per_sample": locate_reference,
        "locate_fast_over_reference": stages["locate_closed_form"] / locate_reference,
        "warm_up_s": first_call_s,
        "frame_terms_us_per_sample": min(frame_runs) * per_sample,
        "stages_us_per_sample": stages,
        "stages_cpu_us_per_sample": stages_cpu,
        "pipeline_us_per_sample": total,
        "pipeline_k1_us_per_sample": total_k1,
        "pipeline_k1_cpu_us_per_sample": total_k1_cpu,
        "pipeline_k2_over_k1": total / total_k1,
        "pipeline_k2_over_k1_cpu": total_cpu / total_k1_cpu,
        "contacts_default_k": default_k,
        "contacts_tested_share": max(tested) if tested else 0.0,
        "multi": multi,
        "floor_us_per_sample": floor,
        "pipeline_over_floor": total / floor,
        "pipeline_cpu_us_per_sample": total_cpu,
        "floor_cpu_us_per_sample": floor_cpu,
        "pipeline_over_floor_cpu": total_cpu / floor_cpu,
        "accel_numpy_us_per_sample": numpy_solve,
        "accel_cvxpy_us_per_sample": cvxpy_solve,
        "cvxpy_over_numpy": cvxpy_solve / numpy_solve,
    }


def _two_links(robot: RobotModel) -> tuple[str, str]:
    """The two links pushed at once: both forearms where the robot has them, else the last
    two searched links."""
    wanted = ("left_elbow_link", "right_elbow_link")
    if all(name in robot.search_links for name in wanted):
        return wanted
    return robot.search_links[-2], robot.search_links[-1]
