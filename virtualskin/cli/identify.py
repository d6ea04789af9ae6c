"""``vskin identify``: a payload's mass, centre of mass and inertia from a log's persistent residual."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click

from virtualskin.errors import PipelineError
from virtualskin.files import atomic_write_text


def _load(path: str, robot_name: str | None) -> tuple[Any, Any]:
    """The dataset at ``path`` and its robot (``robot_name`` overrides the dataset's)."""
    from virtualskin.data.dataset import load_dataset
    from virtualskin.models.robot import RobotModel

    dataset = load_dataset(path)
    name = robot_name or _robot_of(dataset.meta)
    return dataset, RobotModel.load(name)


def _robot_of(meta: dict[str, Any]) -> str:
    robot = meta.get("robot")
    if isinstance(robot, dict):
        config = robot.get("config")
        robot = config if config and Path(config).is_file() else robot.get("name")
    if not robot:
        raise PipelineError("the dataset's meta.json names no robot; pass --robot NAME")
    return str(robot)


def _truth_of(meta: dict[str, Any]) -> Any:
    from virtualskin.pipeline.identify import Payload

    payload = (meta.get("truth") or {}).get("payload")
    return Payload.from_dict(payload) if payload else None


def _fmt(x: float, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}g}"


def result_table(result: Any, truth: Any | None) -> str:
    """The table ``vskin identify`` prints: estimate, ± one standard deviation, truth, error."""
    import numpy as np

    from virtualskin.pipeline.identify import inertia_about_origin

    pay = result.payload
    rows: list[tuple[str, float, float, float | None]] = [("mass [kg]", pay.mass, result.std["mass"][0],
                                                          truth.mass if truth else None)]
    for i, axis in enumerate("xyz"):
        rows.append((f"com {axis} [m]", pay.com[i], result.std["com"][i],
                     truth.com[i] if truth else None))
    names = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
    for i, name in enumerate(names):
        rows.append((f"{name} CoM [kg m2]", pay.inertia[i], result.std["inertia"][i],
                     truth.inertia[i] if truth else None))
    origin = inertia_about_origin(result.params)
    truth_origin = inertia_about_origin(truth.params()) if truth else None
    for i, name in enumerate(names[:3]):
        rows.append((f"{name} origin [kg m2]", origin[i], result.std["inertia_origin"][i],
                     float(truth_origin[i]) if truth_origin is not None else None))
    lines = [f"{'quantity':22s} {'estimate':>11s} {'± std':>10s}"
             + (f" {'truth':>11s} {'error':>11s}" if truth else "")]
    for label, value, std, true in rows:
        line = f"{label:22s} {_fmt(value):>11s} {_fmt(std, 2):>10s}"
        if true is not None:
            err = value - true
            rel = f" ({100 * err / true:+.1f} %)" if abs(true) > 1e-9 and "com" not in label \
                and label.split()[0] in ("mass", "ixx", "iyy", "izz") else ""
            line += f" {_fmt(true):>11s} {_fmt(err, 3):>11s}{rel}"
        lines.append(line)
    if truth:
        com_err = float(np.linalg.norm(np.array(pay.com) - np.array(truth.com)))
        lines.append(f"{'|com error| [m]':22s} {_fmt(com_err, 3):>11s}")
    return "\n".join(lines)


@click.command("identify")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--link", default=None, help="Link the payload is fixed to (default: the link that "
              "best explains the persistent residual).")
@click.option("--window", default=None, metavar="T0:T1", help="Time window [s] (either side may be empty).")
@click.option("--baseline", type=click.Path(exists=True, file_okay=False), default=None,
              metavar="DATASET2", help="A log of the same motion without the payload: its δE is "
                                      "subtracted (cancels model error and constant biases).")
@click.option("--method", type=click.Choice(["ols", "wls", "lmi"]), default="lmi", show_default=True,
              help="Least squares, weighted least squares, or weighted LS with the pseudo-inertia ⪰ 0.")
@click.option("--box", default=None, metavar="x0,x1,y0,y1,z0,z1",
              help="Bounding box of the payload in the link frame [m] (lmi only).")
@click.option("--lowpass", "lowpass_hz", type=float, default=2.0, show_default=True,
              help="Zero-phase low-pass of regressor and residual [Hz]; 0 turns it off.")
@click.option("--max-condition", type=float, default=1000.0, show_default=True,
              help="Refuse to identify above this condition number of the scaled regressor.")
@click.option("--bootstrap", type=int, default=100, show_default=True,
              help="Block-bootstrap resamples for the uncertainties (0: OLS covariance).")
@click.option("--biases/--no-biases", default=None,
              help="Fit constant sensor biases alongside: joint-torque offsets, F/T and "
                   "accelerometer biases (the fit then uses every DoF row). Default: on "
                   "without --baseline, off with it (the baseline cancels them).")
@click.option("--robot", "robot_name", default=None, help="Robot config (default: the dataset's).")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True,
              help="The payload TOML to write.")
def identify_cmd(dataset: str, link: str | None, window: str | None, baseline: str | None,
                 method: str, box: str | None, lowpass_hz: float, max_condition: float,
                 bootstrap: int, biases: bool | None, robot_name: str | None, output: str) -> None:
    """Identify a payload (mass, CoM, inertia) rigidly fixed on a link from DATASET."""
    import numpy as np

    from virtualskin.pipeline import identify as ident

    bounding_box = ident.BoundingBox.parse(box) if box else None
    if bounding_box is not None and method != "lmi":
        raise PipelineError(f"--box needs --method lmi (got {method})")
    if biases is None:
        biases = baseline is None
    data, robot = _load(dataset, robot_name)
    if link is not None:
        robot.link(link)
    if "t" not in data.signals.columns or len(data.signals) < 2:
        raise PipelineError(f"dataset {dataset} has no time column or fewer than 2 samples")
    window_s = ident.parse_window(window, data.signals["t"].to_numpy(dtype=float))
    series = ident.residual_series(robot, data.signals, biases=biases or baseline is not None)
    params = ident.IdentifyParams(method=method, link=link, box=bounding_box,
                                  lowpass_hz=lowpass_hz if lowpass_hz > 0 else None,
                                  max_condition=max_condition, bootstrap=max(bootstrap, 0),
                                  biases=biases)
    if baseline is not None:
        base_data, _ = _load(baseline, robot.name)
        base_series = ident.residual_series(robot, base_data.signals, biases=True)
        series = ident.subtract_baseline_debiased(robot, series, base_series, params)
    mask = (series.t >= window_s[0] - 1e-12) & (series.t <= window_s[1] + 1e-12)
    if not np.any(mask):
        raise PipelineError(f"window {window_s[0]:g}:{window_s[1]:g} s holds no sample")
    series = series.select(mask)
    result = ident.identify_payload(robot, series.t, series.q, series.v, series.a, series.residual,
                                    params, nuisance=series.nuisance,
                                    nuisance_names=series.nuisance_names, kernel=series.kernel,
                                    accel_response=series.accel_response)
    truth = _truth_of(data.meta)
    document = ident.identification_document(result, dataset=str(dataset), baseline=baseline,
                                             truth=truth)
    atomic_write_text(Path(output), ident.to_toml(document))

    if result.selection is not None:
        click.echo(f"link: {result.selection.verdict()}")
    else:
        click.echo(f"link: {result.payload.link} (given)")
    click.echo(result_table(result, truth))
    click.echo(f"method {result.method}, window {result.window[0]:.2f}:{result.window[1]:.2f} s, "
               f"condition number {result.condition_number:.3g}, "
               f"{result.n_samples_fit} samples fitted, {result.n_samples_heldout} held out")
    click.echo(f"held-out residual RMS {result.heldout_rms_before:.4g} -> {result.heldout_rms_after:.4g} "
               f"({100 * result.heldout_reduction:.1f} % reduction)")
    sensor_biases = {k: v for k, v in result.biases.items() if not k.startswith("tau_offset.")}
    if sensor_biases:
        click.echo("fitted sensor biases: " + ", ".join(f"{k} {v:+.3g}" for k, v in sensor_biases.items()))
    for note in result.notes:
        click.echo(f"note: {note}")
    click.echo(f"wrote {output}")
