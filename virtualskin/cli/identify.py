"""``vskin identify``: a payload's inertia from a persistent residual, or (``--joints``) joint friction."""

from __future__ import annotations

import math
from typing import Any

import click

from virtualskin.cli.params import POSITIVE, LibraryChoice, LibraryDefault


def _methods() -> tuple[str, ...]:
    from virtualskin.pipeline.identify import METHODS

    return tuple(METHODS)


def _default(name: str) -> LibraryDefault:
    """The library's default of ``identify_dataset``'s parameter ``name``."""

    def read() -> Any:
        from virtualskin.pipeline.identify.run import DEFAULTS

        return getattr(DEFAULTS, name)

    return LibraryDefault(read)


class WindowType(click.ParamType):
    """``T0:T1`` [s], either side may be empty: a ``(t0, t1)`` pair with None for an open side."""

    name = "window"

    def convert(self, value: Any, param: click.Parameter | None,
                ctx: click.Context | None) -> tuple[float | None, float | None] | None:
        if isinstance(value, tuple):
            return value
        text = str(value)
        if text.strip() in ("", ":"):
            return None
        parts = text.split(":")
        if len(parts) != 2:
            self.fail(f"window '{text}' must be T0:T1 in seconds (e.g. 2:18, 2:, :18)", param, ctx)
        try:
            return (float(parts[0]) if parts[0].strip() else None,
                    float(parts[1]) if parts[1].strip() else None)
        except ValueError:
            self.fail(f"window '{text}' must be T0:T1 in seconds (e.g. 2:18)", param, ctx)


class BoxType(click.ParamType):
    """``x0,x1,y0,y1,z0,z1`` [m]: a ``BoundingBox`` in the link frame."""

    name = "box"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        from virtualskin.errors import PipelineError
        from virtualskin.pipeline.identify import BoundingBox

        if isinstance(value, BoundingBox):
            return value
        text = str(value)
        try:
            bounds = [float(x) for x in text.split(",")]
        except ValueError:
            self.fail(f"box '{text}' must be six numbers x0,x1,y0,y1,z0,z1 [m]", param, ctx)
        if len(bounds) != 6:
            self.fail(f"box '{text}' must be six numbers x0,x1,y0,y1,z0,z1 [m], got {len(bounds)}",
                      param, ctx)
        try:
            return BoundingBox.from_bounds(bounds)
        except PipelineError as err:
            self.fail(f"box '{text}': {err}", param, ctx)


def _fmt(x: float, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}g}"


def result_table(result: Any, truth: Any | None) -> str:
    """The table ``vskin identify`` prints: estimate, ± one standard deviation, truth, error."""
    import numpy as np

    from virtualskin.models.inertia import inertia_about_origin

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


def segments_table(segments: Any, truth: Any | None, truth_times: tuple[float | None, float | None]
                   ) -> str:
    """The table of ``vskin identify --detect``: one line per identified segment (number, link,
    start, end [s], mass [kg], explained share) and, with a truth, its errors (start, end [s],
    mass [%], CoM [mm]); then one ``refused:`` line per refused segment."""
    import numpy as np

    width = max([24] + [len(item.identification.holder) for item in segments
                        if item.identification is not None])
    header = (f"{'segment':>7s} {'link':{width}s} {'start [s]':>9s} {'end [s]':>9s} {'mass [kg]':>9s} "
              f"{'explained':>9s}")
    if truth is not None:
        header += f" {'start err':>9s} {'end err':>9s} {'mass err':>9s} {'CoM err':>8s}"
    lines = [header]
    refused = []
    for k, item in enumerate(segments, start=1):
        seg = item.segment
        if item.identification is None:
            refused.append(f"refused: {item.refusal}")
            continue
        pay = item.identification.payload
        start = "open" if seg.open_start else f"{seg.start:.2f}"
        end = "open" if seg.open_end else f"{seg.end:.2f}"
        line = (f"{k:>7d} {item.identification.holder:{width}s} {start:>9s} {end:>9s} {pay.mass:>9.3f} "
                f"{100 * item.explained_share:>7.1f} %")
        if truth is not None:
            def err(value: float, true: float | None, is_open: bool) -> str:
                if true is None:
                    return "open ok" if is_open else "-"
                return "-" if is_open else f"{value - true:+.3f}"
            com = float(np.linalg.norm(np.array(pay.com) - np.array(truth.com)))
            line += (f" {err(seg.start, truth_times[0], seg.open_start):>9s}"
                     f" {err(seg.end, truth_times[1], seg.open_end):>9s}"
                     f" {100 * (pay.mass / truth.mass - 1):>+7.1f} %"
                     f" {1000 * com:>5.1f} mm" + ("" if pay.link == truth.link else " (wrong link)"))
        lines.append(line)
    if truth is not None:
        times = ", ".join(f"{label} {'-' if x is None else f'{x:.2f} s'}"
                          for label, x in zip(("attach", "detach"), truth_times, strict=True))
        lines.append(f"truth: {truth.link}, {truth.mass:.3f} kg, {times}")
    return "\n".join(lines + refused)


def _supports() -> tuple[str, ...]:
    from virtualskin.pipeline.identify import SUPPORTS

    return SUPPORTS


def _joint_default(name: str) -> LibraryDefault:
    """The library's default of ``JointIdentifyParams``'s field ``name``."""

    def read() -> Any:
        from virtualskin.pipeline.identify import JointIdentifyParams

        return getattr(JointIdentifyParams(), name)

    return LibraryDefault(read)


JOINT_TRUTH_KEYS = (("coulomb", "coulomb_nm"), ("viscous", "viscous_nms"), ("scale", "scale"))


def joints_table(calibration: Any, truth: dict[str, dict[str, float]] | None) -> str:
    """The per-joint table of ``vskin identify --joints``: each parameter ± 1σ, a ``*`` when the
    motion identified it (else the prior is kept), the flags ``OCVS`` (offset, Coulomb,
    viscous, scale; ``-`` where not identifiable) and, with a truth, the relative errors."""
    header = (f"{'joint':28s} {'offset [Nm]':>15s} {'coulomb [Nm]':>15s} {'viscous [Nms]':>15s} "
              f"{'scale':>15s} {'ident':>5s}")
    if truth:
        header += f" {'coulomb err':>11s} {'viscous err':>11s} {'scale err':>9s}"
    lines = [header]
    for i, joint in enumerate(calibration.joints):
        cells = [f"{calibration.values[i, k]:+8.3f}±{calibration.std[i, k]:<5.3f}"
                 + ("*" if calibration.identifiable[i, k] else " ") for k in range(4)]
        flags = "".join(letter if calibration.identifiable[i, k] else "-" for k, letter in enumerate("OCVS"))
        line = f"{joint:28s} " + " ".join(f"{c:>15s}" for c in cells) + f" {flags:>5s}"
        if truth:
            true = truth.get(joint, {})
            errors = []
            for k, (_, key) in zip((1, 2, 3), JOINT_TRUTH_KEYS, strict=True):
                value = true.get(key)
                if value is None or abs(value) < 1e-12:
                    errors.append("-")
                else:
                    errors.append(f"{100 * (calibration.values[i, k] / value - 1):+.1f} %")
            line += f" {errors[0]:>11s} {errors[1]:>11s} {errors[2]:>9s}"
        lines.append(line)
    return "\n".join(lines)


def identify_joints_command(dataset: str, window: tuple[float | None, float | None] | None,
                            robot_name: str | None, output: str, support: str, sign_velocity: float,
                            lowpass_hz: float) -> None:
    """``vskin identify --joints``: fit, print the table, write ``joints.toml`` safely."""
    from pathlib import Path

    from virtualskin.files import check_output
    from virtualskin.models.joints import JOINTS_MARKER
    from virtualskin.pipeline.identify import JointIdentifyParams, identify_joints_dataset

    inputs = [p for p in Path(dataset).iterdir() if p.is_file()] if Path(dataset).is_dir() else [dataset]
    target = check_output(output, JOINTS_MARKER, overwrite=True, inputs=inputs)
    params = JointIdentifyParams(sign_velocity=sign_velocity, support=support,
                                 lowpass_hz=lowpass_hz if lowpass_hz > 0 else None)
    result = identify_joints_dataset(dataset, robot=robot_name, window=window, params=params)
    fit = result.fit
    click.echo(f"support: {fit.support} ({fit.rows_per_sample} rows per sample, {fit.n_samples} samples); "
               f"residual RMS {fit.residual_rms_before:.4g} -> {fit.residual_rms_after:.4g} N·m")
    click.echo(joints_table(fit.calibration, result.truth))
    click.echo("* identified (else the prior is kept); OCVS: offset, Coulomb, viscous, scale")
    grouped: dict[str, list[str]] = {}
    for joint, why in fit.reasons.items():
        grouped.setdefault("; ".join(f"{p} ({r})" for p, r in why.items()), []).append(joint)
    for reason, names in grouped.items():
        click.echo(f"not identified: {', '.join(names)}: {reason}")
    for note in fit.notes:
        click.echo(f"note: {note}")
    fit.calibration.write(target)
    click.echo(f"wrote {output}")


@click.command("identify")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--link", default=None, help="Link the payload is fixed to, or A+B for a body held by "
              "two links (default: the link, or the pair of the two hands, that best explains the "
              "persistent residual).")
@click.option("--window", type=WindowType(), default=None, metavar="T0:T1",
              help="Time window [s] (either side may be empty).")
@click.option("--baseline", type=click.Path(exists=True, file_okay=False), default=None,
              metavar="DATASET2", help="A log of the same motion without the payload: its δE is "
                                      "subtracted (cancels model error and constant biases).")
@click.option("--method", type=LibraryChoice(_methods), default=_default("method"), show_default=True,
              help="Least squares, weighted least squares, or weighted LS with the pseudo-inertia ⪰ 0.")
@click.option("--box", type=BoxType(), default=None, metavar="x0,x1,y0,y1,z0,z1",
              help="Bounding box of the payload in the link frame [m] (lmi only).")
@click.option("--lowpass", "lowpass_hz", type=float, default=_default("lowpass_hz"), show_default=True,
              help="Zero-phase low-pass of regressor and residual [Hz]; 0 turns it off.")
@click.option("--max-condition", type=float, default=_default("max_condition"), show_default=True,
              help="Refuse to identify above this condition number of the scaled regressor.")
@click.option("--bootstrap", type=int, default=_default("bootstrap"), show_default=True,
              help="Block-bootstrap resamples for the uncertainties (0: OLS covariance).")
@click.option("--biases/--no-biases", default=None,
              help="Fit constant sensor biases alongside: joint-torque offsets, F/T and "
                   "accelerometer biases (the fit then uses every DoF row). Default: on "
                   "without --baseline, off with it (the baseline cancels them).")
@click.option("--robot", "robot_name", default=None, help="Robot config (default: the dataset's).")
@click.option("--detect", is_flag=True,
              help="Find the payload segments (attach, detach, link) in the log and identify each, "
                   "with the log's payload-free stretches as the baseline (not with --baseline; "
                   "--window restricts the log the detection sees).")
@click.option("--joints", is_flag=True,
              help="Identify joint friction and torque constants instead of a payload, from a "
                   "force-free calibration log (vskin simulate calibrate / calibrate-hanging).")
@click.option("--support", type=LibraryChoice(_supports), default=_joint_default("support"),
              show_default=True, help="--joints: feet (standing) or weld (hanging); auto reads the log.")
@click.option("--sign-velocity", type=POSITIVE, default=_joint_default("sign_velocity"),
              show_default=True, metavar="RAD_S",
              help="--joints: velocity scale of the smoothed sign tanh(dq / v) [rad/s].")
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True,
              help="The payload TOML to write (with --joints: the joints.toml).")
@click.pass_context
def identify_cmd(ctx: click.Context, dataset: str, link: str | None,
                 window: tuple[float | None, float | None] | None,
                 baseline: str | None, method: str, box: Any, lowpass_hz: float, max_condition: float,
                 bootstrap: int, biases: bool | None, robot_name: str | None, detect: bool, joints: bool,
                 support: str,
                 sign_velocity: float, output: str) -> None:
    """Identify a payload (mass, CoM, inertia) rigidly fixed on a link from DATASET; with
    --joints, each joint's torque offset, Coulomb and viscous friction and torque-constant scale."""
    from click.core import ParameterSource

    from virtualskin.pipeline.identify import METHODS, identify_dataset, write_document
    from virtualskin.pipeline.identify.segments import OWN_PREFIX

    def given(name: str) -> bool:
        return ctx.get_parameter_source(name) not in (ParameterSource.DEFAULT, None)

    if joints:
        payload_only = [f"--{name.replace('_', '-')}" for name in
                        ("link", "baseline", "method", "box", "max_condition", "bootstrap", "biases",
                         "detect")
                        if given(name)]
        if payload_only:
            raise click.UsageError(f"{', '.join(payload_only)} apply to payload identification, not --joints")
        joint_lowpass = lowpass_hz if given("lowpass_hz") else _joint_default("lowpass_hz")()
        identify_joints_command(dataset, window, robot_name, output, support, sign_velocity,
                                joint_lowpass or 0.0)
        return
    joint_only = [f"--{name.replace('_', '-')}" for name in ("support", "sign_velocity")
                  if given(name)]
    if joint_only:
        raise click.UsageError(f"{', '.join(joint_only)} need --joints")
    if box is not None and not METHODS[method].constrained:
        raise click.UsageError(f"--box needs --method lmi (got {method})")
    if detect and baseline is not None:
        raise click.UsageError("--detect uses the log's own payload-free stretches as the baseline; "
                               "it cannot be combined with --baseline")
    outcome = identify_dataset(dataset, robot=robot_name, link=link, window=window, baseline=baseline,
                               method=method, box=box, lowpass_hz=lowpass_hz,
                               max_condition=max_condition, bootstrap=bootstrap, biases=biases,
                               detect=detect)
    write_document(output, outcome.document)

    result, truth = outcome.identification, outcome.truth
    if detect:
        click.echo(segments_table(outcome.segments, truth, outcome.truth_times))
        for note in outcome.notes:
            click.echo(f"note: {note}")
        click.echo("strongest segment:")
    if result.selection is not None:
        click.echo(f"link: {result.selection.verdict()}")
    else:
        click.echo(f"link: {result.holder} (given)"
                   + (f"; a body held by two links, parameters about {result.payload.link}"
                      if result.links else ""))
    click.echo(result_table(result, truth))
    click.echo(f"method {result.method}, window {result.window[0]:.2f}:{result.window[1]:.2f} s, "
               f"condition number {result.condition_number:.3g}, "
               f"{result.n_samples_fit} samples fitted, {result.n_samples_heldout} held out")
    click.echo(f"held-out residual RMS {result.heldout_rms_before:.4g} -> {result.heldout_rms_after:.4g} "
               f"({100 * result.heldout_reduction:.1f} % reduction)")
    own = f"{OWN_PREFIX}."
    sensor_biases = {k: v for k, v in result.biases.items()
                     if not k.startswith(("tau_offset.", own))}
    if sensor_biases:
        click.echo("fitted sensor biases: " + ", ".join(f"{k} {v:+.3g}" for k, v in sensor_biases.items()))
    own_error = {k.removeprefix(own): v for k, v in result.biases.items() if k.startswith(own)}
    if own_error:
        click.echo("holder link's own parameter error, fitted with the payload: "
                   + ", ".join(f"{k} {v:+.3g}" for k, v in own_error.items()))
    for note in result.notes:
        click.echo(f"note: {note}")
    click.echo(f"wrote {output}")
