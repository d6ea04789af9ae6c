"""The whole identification of a payload from the untared residual δE: fit, trust, selection, biases.

The robot model does not know the payload, so the untared residual of the equation of motion
``δE = RNEA(q, v, a) − τ − Σ J_cᵀ f_c`` is ``−φ`` (plus noise and model error): the fit is
``−δE = A π`` with ``A = J_Lᵀ Y_L`` stacked over time (``regressor``), optionally with constant
sensor biases alongside, checked by its condition number, a cross-fitted held-out residual
and block-bootstrap uncertainties.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from virtualskin.pipeline.identify.excitation import excitation_hint, weak_parameters
from virtualskin.pipeline.identify.filters import lowpass
from virtualskin.pipeline.identify.fit import (
    BoundingBox,
    Fit,
    condition_number,
    demean_rows,
    fit_payload,
    method_spec,
    offset_columns,
    orthonormal_basis,
    project_out,
    project_samples,
    sample_basis,
    solve_ols,
)
from virtualskin.pipeline.identify.regressor import (
    IntArray,
    check_holder,
    embed_internal,
    embed_rows,
    holder_links,
    holder_name,
    prepared_regressor,
    row_groups,
    sampling_strides,
    weight_groups,
)
from virtualskin.pipeline.identify.selection import LinkSelection, hand_pair, select_link
from virtualskin.pipeline.identify.series import IMU_BIAS_NAMES
from virtualskin.pipeline.identify.uncertainty import (
    block_statistics,
    bootstrap_params,
    delta_method_std,
    derived_quantities,
    ols_covariance,
    time_blocks,
)

if TYPE_CHECKING:
    from virtualskin.models.robot import RobotModel

from virtualskin.errors import PipelineError
from virtualskin.models.conventions import FloatArray
from virtualskin.models.inertia import Payload, inertia_about_origin, pseudo_inertia


class RefusedError(PipelineError):
    """The data cannot identify a payload (too short, no motion, ill-conditioned): the
    refusal, with the condition number when it was computed (``condition_number``, else nan)."""

    def __init__(self, message: str, condition_number: float = math.nan) -> None:
        super().__init__(message)
        self.condition_number = condition_number


@dataclass(frozen=True)
class IdentifyParams:
    """Parameters of the identification.

    ``method``: a key of ``METHODS`` (ols | wls | lmi). ``link``: the payload's link, None to
    select it among ``candidate_links`` (None: every moving link). ``box``: bounding box in the link frame
    (lmi only). ``biases``: fit constant sensor biases alongside (a torque offset per joint,
    and the ``nuisance`` columns given to ``identify_payload``: F/T and accelerometer
    biases); the fit then uses every DoF row. ``lowpass_hz``: zero-phase low-pass of
    regressor, nuisance and residual [Hz] (None: off). ``max_samples``: subsample to at most
    this many samples after filtering. ``block_s``: time block for held-out and bootstrap [s];
    ``folds``: blocks ``k`` with ``k % folds == f`` form fold ``f`` of the held-out
    cross-fitting. ``bootstrap``: number of resamples (0: covariance and delta method).
    ``max_condition``: larger condition numbers are refused.
    ``min_duration_s``, ``min_samples``: shorter windows are refused.
    ``min_rotation_rad_s``: RMS angular velocity of the link below which the data is called
    "no motion". ``seed``: bootstrap draws.
    """

    method: str = "lmi"
    link: str | None = None
    box: BoundingBox | None = None
    biases: bool = True
    lowpass_hz: float | None = 2.0
    max_samples: int = 5000
    block_s: float = 1.0
    folds: int = 4
    bootstrap: int = 100
    max_condition: float = 1000.0
    min_duration_s: float = 4.0
    min_samples: int = 100
    min_rotation_rad_s: float = 0.02
    seed: int = 0
    candidate_links: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Identification:
    """The identified payload and how far to trust it.

    ``params``: (10,) about the link origin, Pinocchio's order. ``param_std_ols``: (10,) from
    the OLS covariance of the (weighted, bias-projected) fit. ``std``: standard deviations of
    ``mass``, ``com`` (3), ``inertia`` (6, about the CoM), ``inertia_origin`` (6).
    ``heldout_rms_before/after``: cross-fitted RMS of δE on the link's rows, before and after
    adding the payload, each fold predicted by the fit (payload and biases) on the other
    folds [mixed N and N·m];
    ``heldout_group_rms``: the same per group (``base_force`` [N], ``base_moment`` [N·m],
    ``joints`` [N·m]) as (before, after). ``biases``: name → fitted constant bias.
    ``rows``: the DoF rows fitted. ``explained_share``: ``1 − energy after / before`` of the
    filtered residual on the link's rows (biases removed) over the fitted samples where the
    payload is fully present (``presence`` ≥ 0.999; all fitted samples without ``presence``).
    ``links``: of a body held by two links, both (``payload.link`` is the first, the frame of
    ``params``); () for one link.
    """

    payload: Payload
    params: FloatArray
    method: str
    condition_number: float
    min_eig_pseudo_inertia: float
    param_std_ols: FloatArray
    std: dict[str, FloatArray]
    uncertainty_method: str
    heldout_rms_before: float
    heldout_rms_after: float
    heldout_group_rms: dict[str, tuple[float, float]]
    n_samples_fit: int
    n_samples_heldout: int
    window: tuple[float, float]
    rows: IntArray
    biases: dict[str, float] = field(default_factory=dict)
    selection: LinkSelection | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    explained_share: float = math.nan
    links: tuple[str, ...] = ()

    @property
    def holder(self) -> str:
        """The link, or ``"A+B"`` of a body held by two links (``IdentifyParams.link``)."""
        return holder_name(self.links) if self.links else self.payload.link

    @property
    def heldout_reduction(self) -> float:
        """Relative reduction of the held-out RMS, ``1 − after / before``."""
        return 1.0 - self.heldout_rms_after / self.heldout_rms_before if self.heldout_rms_before else math.nan


def _bias_values(robot: RobotModel, rows: IntArray, fit: Fit, names: Sequence[str]) -> dict[str, float]:
    """Fitted biases by name: ``tau_offset.<joint>`` [N·m] (``τ_meas = τ + offset``), then the
    bias of each nuisance column (``ft.<sensor>.<axis>`` [N, N·m], ``imu.b<axis>`` [m/s²])."""
    out: dict[str, float] = {}
    for i, row in enumerate(rows):
        if row >= 6 and fit.offset[i] != 0.0:
            # δE = ... − τ_meas, so an offset o adds −o to δE, i.e. +o to the payload force.
            out[f"tau_offset.{robot.joint_names[row - 6]}"] = float(fit.offset[i])
    # A nuisance column is δE's change per unit bias and the fit explains −δE: bias = −β.
    out.update({name: -float(x) for name, x in zip(names, fit.beta, strict=True)})
    return out


ACCEL_BIAS_TOL = 1e-3
"""[m/s²] The accelerometer-bias passes of ``identify_payload`` stop when a pass moves the
bias by less than this on every axis."""

ACCEL_BIAS_PASSES = 4
"""At most this many accelerometer-bias passes of ``identify_payload`` after the first."""


def _joined(a: FloatArray | None, b: FloatArray | None) -> FloatArray | None:
    """Per-sample columns (N, k, s) side by side; None when neither is given."""
    if a is None or b is None:
        return b if a is None else a
    return np.concatenate([a, b], axis=2)


class _Elimination:
    """What the fit eliminates before solving for ``π``, applied to (N, k, …) arrays: the
    per-sample unknowns (each sample's rows projected, ``sample_basis``), the constant offsets
    of ``offset_rows`` (demeaned; with per-sample unknowns, as constant columns) and the
    constant bias columns ``nuis`` (N, k, n_b) (projected out of the stacked problem)."""

    def __init__(self, nuis: FloatArray | None, offset_rows: NDArray[np.bool_] | None,
                 per_sample: FloatArray | None, n: int) -> None:
        self.offset_rows = offset_rows
        self.n = n
        self.samples: FloatArray | None = None
        columns = nuis
        if per_sample is not None:
            self.samples = sample_basis(per_sample)
            if offset_rows is not None and np.any(offset_rows):
                extra = offset_columns(n, offset_rows)
                columns = extra if columns is None else np.concatenate([columns, extra], axis=2)
            self.offset_rows = None
            columns = None if columns is None else project_samples(columns, self.samples)
        self.basis = (None if columns is None else
                      orthonormal_basis(demean_rows(columns, self.offset_rows).reshape(-1, columns.shape[2])))

    def sample_rank(self) -> FloatArray:
        """(N,) the dimensions the per-sample unknowns take out of each sample's rows."""
        if self.samples is None:
            return np.zeros(self.n)
        return np.count_nonzero(np.any(self.samples != 0, axis=1), axis=1).astype(float)

    def regressor(self, A: FloatArray) -> FloatArray:
        """``A`` (N, k, 10) with everything eliminated."""
        A = project_samples(demean_rows(A, self.offset_rows), self.samples)
        flat, _ = project_out(A.reshape(-1, 10), np.zeros(A.shape[0] * A.shape[1]), self.basis)
        return flat.reshape(A.shape)

    def residual(self, b: FloatArray) -> FloatArray:
        """``b`` (N, k) with everything eliminated."""
        b = project_samples(demean_rows(b, self.offset_rows), self.samples)
        _, flat = project_out(np.zeros((b.size, 0)), b.reshape(-1), self.basis)
        return flat.reshape(b.shape)


def identify_payload(robot: RobotModel, t: FloatArray, q: FloatArray, v: FloatArray, a: FloatArray,
                     residual: FloatArray, params: IdentifyParams | None = None,
                     nuisance: FloatArray | None = None, nuisance_names: Sequence[str] = (),
                     kernel: FloatArray | None = None, accel_response: FloatArray | None = None,
                     *, presence: FloatArray | None = None,
                     sample_mask: NDArray[np.bool_] | None = None,
                     sample_nuisance: FloatArray | None = None) -> Identification:
    """Identify a payload from the untared residual of the equation of motion.

    Arguments as ``identify_once``, and ``accel_response``: (N, nv, 3) the change of ``a`` per
    unit accelerometer bias on each IMU axis (``ResidualSeries.accel_response``). The nuisance
    columns remove an accelerometer bias from δE, but the regressor is built from ``a``,
    which still carries it: the payload's own acceleration is then off by a constant, which
    biases the inertia (docs/identify.md). With ``accel_response``, ``params.biases`` and the
    ``imu.b*`` columns (``IMU_BIAS_NAMES``) in ``nuisance``, the fit is repeated on
    ``a − Δa b̂`` and ``δE − N_imu b̂``, ``b̂`` the accelerometer bias fitted so far, on the
    link of the first pass (whose ``selection`` is kept), until a pass moves ``b̂`` by less
    than ``ACCEL_BIAS_TOL`` (at most ``ACCEL_BIAS_PASSES`` passes more; the regressor's bias
    leaks into ``b̂``, a fraction of the error at each pass). The ``imu.b*`` biases
    reported are the total ``b̂``; the held-out check uses ``b̂`` from the whole window.
    ``presence``, ``sample_mask``, ``sample_nuisance``: as ``identify_once``, on every pass.
    """
    result = identify_once(robot, t, q, v, a, residual, params, nuisance, nuisance_names, kernel,
                           presence=presence, sample_mask=sample_mask, sample_nuisance=sample_nuisance)
    p = params or IdentifyParams()
    names = list(nuisance_names)
    if (accel_response is None or nuisance is None or not p.biases
            or not all(name in names for name in IMU_BIAS_NAMES)):
        return result
    columns = nuisance[:, :, [names.index(name) for name in IMU_BIAS_NAMES]]
    fixed = replace(p, link=result.holder)
    selection = result.selection
    bias = np.zeros(3)
    for _ in range(ACCEL_BIAS_PASSES):
        step = accelerometer_bias(result)
        bias = bias + step
        result = identify_once(robot, t, q, v, a - accel_response @ bias, residual - columns @ bias,
                               fixed, nuisance, nuisance_names, kernel,
                               presence=presence, sample_mask=sample_mask,
                               sample_nuisance=sample_nuisance)
        if np.max(np.abs(accelerometer_bias(result))) <= ACCEL_BIAS_TOL:
            break
    biases = dict(result.biases)
    for name, value in zip(IMU_BIAS_NAMES, bias, strict=True):
        biases[name] += float(value)
    return replace(result, biases=biases, selection=selection)


def accelerometer_bias(result: Identification) -> FloatArray:
    """The fitted accelerometer bias ``(3,)`` [m/s²] (IMU frame, ``measured = true + bias``)."""
    missing = [name for name in IMU_BIAS_NAMES if name not in result.biases]
    if missing:
        raise PipelineError(f"the identification fitted no accelerometer bias ({', '.join(missing)} "
                            "missing): fit with biases and the bias columns of residual_series")
    return np.array([result.biases[name] for name in IMU_BIAS_NAMES])


def identify_once(robot: RobotModel, t: FloatArray, q: FloatArray, v: FloatArray, a: FloatArray,
                  residual: FloatArray, params: IdentifyParams | None = None,
                  nuisance: FloatArray | None = None, nuisance_names: Sequence[str] = (),
                  kernel: FloatArray | None = None, *, presence: FloatArray | None = None,
                  sample_mask: NDArray[np.bool_] | None = None,
                  sample_nuisance: FloatArray | None = None) -> Identification:
    """Identify a payload from the untared residual of the equation of motion, in one pass.

    ``t``: (N,) time [s], uniformly sampled; ``q`` (N, nq), ``v`` (N, nv), ``a`` (N, nv): the
    state and the kinematic accelerations the residual was computed with; ``residual``:
    (N, nv) ``δE = RNEA(q, v, a) − τ − Σ J_cᵀ f_c`` [N, N·m], untared (or minus a baseline's).
    ``nuisance``: (N, nv, n_b) the change of δE per unit of each constant bias
    (``bias_columns``), named by ``nuisance_names``; used when ``params.biases``.
    ``kernel``: the filter ``K`` the accelerations and the residual carry
    (``ResidualSeries.kernel``, at the period of ``t``): the regressor is built the same way
    (``prepared_regressor``). None: the plain ``Y(q, v, a)`` (accelerations taken as exact).
    The reported payload is the fit on the whole window; the held-out check cross-fits
    ``folds`` folds of interleaved ``block_s`` blocks (each predicted by a fit without it).

    ``presence``: (N,) in [0, 1], the share of the payload present at each sample (a payload
    that comes and goes): the payload regressor is multiplied by it before filtering, so the
    samples with presence 0 pin the constant biases alone. ``sample_mask``: (N,) bool, the
    samples that enter the fit, the held-out folds and the bootstrap (the others, e.g.
    transitions, are only filtered through). None: presence 1 and every sample.
    ``sample_nuisance``: (N, nv, s) columns of unknowns free at each sample (e.g. the wrenches
    of stance feet without F/T): low-passed like the residual (pass them unfiltered), then
    projected out of each sample's rows of the regressor, the residual and the bias columns
    (least squares per sample) before the link selection, the stacked fit, the held-out folds
    (each held-out sample's own unknowns fitted) and the bootstrap. None: no such unknowns.
    Too short, unmoving or ill-conditioned data raise ``RefusedError``.
    """
    p = params or IdentifyParams()
    method = method_spec(p.method)  # an unknown method fails first
    if p.box is not None and not method.constrained:
        raise PipelineError(f"a bounding box needs --method lmi (got '{p.method}')")
    t = np.asarray(t, dtype=float)
    residual = np.asarray(residual, dtype=float)
    n = t.shape[0]
    if residual.shape != (n, robot.nv):
        raise PipelineError(f"residual must be (N, {robot.nv}), got {residual.shape}")
    if nuisance is not None and (nuisance.shape[:2] != (n, robot.nv)
                                 or len(nuisance_names) != nuisance.shape[2]):
        raise PipelineError(f"nuisance must be (N, {robot.nv}, n_b) with n_b names; got "
                            f"{nuisance.shape} and {len(nuisance_names)} names")
    if sample_nuisance is not None and (np.ndim(sample_nuisance) != 3
                                        or np.shape(sample_nuisance)[:2] != (n, robot.nv)):
        raise PipelineError(f"sample_nuisance must be (N, {robot.nv}, s) = ({n}, {robot.nv}, s), got "
                            f"{np.shape(sample_nuisance)}")
    if p.link is not None:
        check_holder(robot, p.link)  # raises ModelError listing the valid links
    if presence is not None:
        presence = np.asarray(presence, dtype=float)
        if presence.shape != (n,) or not np.all((presence >= 0) & (presence <= 1)):
            raise PipelineError(f"presence must be (N,) = ({n},) with values in [0, 1], got shape "
                                f"{presence.shape}")
    used = np.ones(n, dtype=bool)
    if sample_mask is not None:
        used = np.asarray(sample_mask, dtype=bool)
        if used.shape != (n,):
            raise PipelineError(f"sample_mask must be (N,) = ({n},), got {used.shape}")
    duration = float(t[-1] - t[0]) if n > 1 else 0.0
    n_used = int(np.sum(used))
    duration_used = duration * n_used / n if n > 1 else 0.0
    if n_used < p.min_samples or duration_used < p.min_duration_s:
        raise RefusedError(
            f"the window is too short to identify a payload: {n_used} samples over {duration_used:.2f} s "
            f"(need ≥ {p.min_samples} samples and ≥ {p.min_duration_s:g} s of varied motion)")
    if not np.all(np.isfinite(residual)):
        raise PipelineError("the residual δE holds NaN or inf values in the window")
    dt = duration / (n - 1)
    notes: list[str] = []

    blocks_all = time_blocks(t, p.block_s)
    n_blocks = int(blocks_all.max()) + 1
    if p.folds < 2:
        raise PipelineError(f"the held-out check needs at least 2 folds, got {p.folds}")
    if n_blocks < p.folds:
        raise PipelineError(f"the window ({duration:.2f} s) holds only {n_blocks} blocks of "
                            f"{p.block_s:g} s; need at least {p.folds}")
    pre, stride = sampling_strides(n, dt, p.max_samples)
    keep = np.arange(0, n, stride, dtype=np.int64)
    keep = keep[used[keep]]
    blocks = blocks_all[keep]
    residual_f = lowpass(residual, dt, p.lowpass_hz)[keep]
    n_keep = len(keep)
    per_sample: FloatArray | None = None
    if sample_nuisance is not None and np.shape(sample_nuisance)[2]:
        per_sample = lowpass(np.asarray(sample_nuisance, dtype=float), dt, p.lowpass_hz)[keep]

    # Constant biases on every row: a torque offset per joint row (eliminated by demeaning)
    # and the given nuisance columns (F/T, accelerometer), filtered like the rest.
    nuis: FloatArray | None = None
    names: list[str] = []
    offset_rows: NDArray[np.bool_] | None = None
    all_rows = np.arange(robot.nv, dtype=np.int64)
    if p.biases:
        offset_rows = all_rows >= 6
        if nuisance is not None and nuisance.shape[2]:
            nuis = lowpass(np.asarray(nuisance, dtype=float), dt, p.lowpass_hz)[keep]
            names = list(nuisance_names)

    selection: LinkSelection | None = None
    if p.link is None:
        pair = hand_pair(robot)
        candidates = list(p.candidate_links or [lk.name for lk in robot.links] + ([pair] if pair else []))
        for name in candidates:
            check_holder(robot, name)
        # Joint-torque offsets stay out of the selection: a payload's mean gravity torque on
        # the joint just below it is what tells a link from its parent, and an offset would
        # absorb it (docs/identify.md, "Which link"). With ``presence``, the payload-free
        # samples pin the offsets, so they are fitted (eliminated by demeaning) here too.
        sel_offsets = offset_rows if presence is not None else None
        eliminate = _Elimination(nuis, sel_offsets, per_sample, n_keep)
        b_proj = eliminate.residual(-residual_f)
        stats: dict[str, tuple[FloatArray, FloatArray]] = {}
        own_energy: dict[str, tuple[FloatArray, FloatArray]] = {}
        block_ids = np.unique(blocks)
        shared_rank = eliminate.sample_rank()
        for name in candidates:
            reg_c = prepared_regressor(robot, q, v, a, name, dt, p.lowpass_hz, keep, pre, kernel,
                                       presence)
            A_c = embed_rows(reg_c, all_rows)
            internal_c = embed_internal(reg_c, all_rows)
            if internal_c is None:
                own, b_c = eliminate, b_proj
            else:  # the candidate's own per-sample unknowns: its problem with them eliminated
                own = _Elimination(nuis, sel_offsets, _joined(per_sample, internal_c), n_keep)
                b_c = own.residual(-residual_f)
                removed = own.sample_rank() - shared_rank
                own_energy[name] = (np.array([float(np.sum(b_c[blocks == b] ** 2)) for b in block_ids]),
                                    np.array([float(np.sum(removed[blocks == b])) for b in block_ids]))
            A_proj = own.regressor(A_c)
            H_c, g_c, _ = block_statistics(A_proj.reshape(A_c.shape), b_c, np.ones(robot.nv), blocks)
            stats[name] = (H_c, g_c)
        energy = np.array([float(np.sum(b_proj[blocks == b] ** 2)) for b in block_ids])
        block_rows = np.array([float(np.sum(blocks == b)) * robot.nv for b in block_ids])
        selection = select_link(stats, energy, n_resamples=max(p.bootstrap, 50), seed=p.seed,
                                own=own_energy, block_rows=block_rows)
        link = selection.best
    else:
        link = p.link
    reg = prepared_regressor(robot, q, v, a, link, dt, p.lowpass_hz, keep, pre, kernel, presence)

    rotation_rms = float(np.sqrt(np.mean(np.sum(reg.omega_link ** 2, axis=1))))
    if rotation_rms < p.min_rotation_rad_s:
        raise RefusedError(
            f"no motion: {link} hardly rotates (RMS angular velocity {rotation_rms:.4f} rad/s); "
            f"a payload's inertia needs motion: {excitation_hint(['mc_z', 'I_xx', 'I_yy', 'I_zz'], link)}")

    rows = all_rows if p.biases else reg.rows
    Y = embed_rows(reg, rows)
    force = -residual_f[:, rows]
    fold = blocks % p.folds
    n_fit = len(blocks)

    sn = _joined(None if per_sample is None else per_sample[:, rows], embed_internal(reg, rows))
    offsets_used = None if offset_rows is None else offset_rows[rows]
    A_unit = _Elimination(nuis, offsets_used, sn, n_fit).regressor(Y).reshape(-1, 10)
    cond = condition_number(A_unit)
    if not math.isfinite(cond) or cond > p.max_condition:
        weak = weak_parameters(A_unit)
        raise RefusedError(
            f"the data cannot identify a payload on {link}: condition number of the scaled "
            f"regressor {cond:.3g} > {p.max_condition:g} (weakest: {', '.join(weak)}). "
            f"Motion that would help: {excitation_hint(weak, link)}", cond)

    wgroups = weight_groups(rows)
    basis_s = None if sn is None else sample_basis(sn)

    def fit_on(mask: NDArray[np.bool_]) -> Fit:
        return fit_payload(Y[mask], force[mask], wgroups, p.method, p.box,
                           nuisance=None if nuis is None else nuis[mask], offset_rows=offsets_used,
                           sample_nuisance=None if sn is None else sn[mask])

    fit = fit_on(np.ones(n_fit, dtype=bool))
    cov = ols_covariance(fit.A_eff, fit.b_eff, solve_ols(fit.A_eff, fit.b_eff))
    param_std = np.sqrt(np.maximum(np.diag(cov), 0.0))

    if p.bootstrap > 0:
        H, g, _ = block_statistics(fit.A_eff.reshape(n_fit, len(rows), 10),
                                   fit.b_eff.reshape(n_fit, len(rows)), np.ones(len(rows)), blocks)
        boots = bootstrap_params(H, g, p.method, p.box, p.bootstrap, p.seed)
        derived = np.array([derived_quantities(b) for b in boots])
        spread = np.nanstd(derived, axis=0)
        uncertainty_method = f"block bootstrap ({p.bootstrap} resamples of {p.block_s:g} s blocks)"
        if np.any(boots[:, 0] <= 0):
            notes.append(f"{int(np.sum(boots[:, 0] <= 0))} of {p.bootstrap} bootstrap fits have no "
                         "positive mass")
    else:
        spread = delta_method_std(fit.params, cov)
        uncertainty_method = "OLS covariance, delta method"
    std = {"mass": spread[0:1], "com": spread[1:4], "inertia": spread[4:10],
           "inertia_origin": spread[10:16]}
    inertia_o = inertia_about_origin(fit.params)
    loose = [axis for i, axis in enumerate("xyz")
             if std["inertia_origin"][i] > 0.3 * max(abs(float(inertia_o[i])), 1e-12)]
    if loose:
        notes.append(f"the inertia about {', '.join(loose)} is poorly determined (std > 30 %); "
                     + excitation_hint([f"I_{a}{a}" for a in loose], link))
    if std["mass"][0] > 0.1 * max(abs(fit.params[0]), 1e-12):
        notes.append("the mass is poorly determined (std > 10 %); " + excitation_hint(["m"], link))

    # Held-out check by cross-fitting: each fold of interleaved blocks is predicted by the fit
    # on the other folds; the link's own rows, that fit's biases removed.
    link_pos = np.searchsorted(rows, reg.rows)
    before_parts: list[FloatArray] = []
    after_parts: list[FloatArray] = []
    for f in range(p.folds):
        test = fold == f
        if not np.any(test):
            continue
        fit_f = fit_on(~test)
        corrected = force[test] - fit_f.offset - (nuis[test] @ fit_f.beta if nuis is not None else 0.0)
        basis_t = None if basis_s is None else basis_s[test]
        before_parts.append(project_samples(corrected, basis_t)[:, link_pos])
        after_parts.append(project_samples(corrected - Y[test] @ fit_f.params, basis_t)[:, link_pos])
    before = np.concatenate(before_parts)
    after = np.concatenate(after_parts)

    def rms(x: FloatArray) -> float:
        return float(np.sqrt(np.mean(x ** 2))) if x.size else math.nan

    groups = row_groups(reg.rows)
    group_rms = {}
    for gname, sel in (("base_force", groups == 0), ("base_moment", groups == 1), ("joints", groups == 2)):
        if np.any(sel):
            group_rms[gname] = (rms(before[:, sel]), rms(after[:, sel]))

    # Explained share on the samples where the payload is fully there: the filtered residual
    # (biases of the whole fit removed) before and after adding the payload force.
    present = np.ones(n_fit, dtype=bool) if presence is None else presence[keep] >= 0.999
    explained = math.nan
    if np.any(present):
        debiased = force[present] - fit.offset - (nuis[present] @ fit.beta if nuis is not None else 0.0)
        left = debiased - Y[present] @ fit.params
        if basis_s is not None:
            debiased = project_samples(debiased, basis_s[present])
            left = project_samples(left, basis_s[present])
        energy_before = float(np.sum(debiased[:, link_pos] ** 2))
        explained = (1.0 - float(np.sum(left[:, link_pos] ** 2)) / energy_before if energy_before > 0
                     else math.nan)

    holder = holder_links(link)
    payload = Payload.from_params(holder[0], fit.params)
    eigs = np.linalg.eigvalsh(pseudo_inertia(fit.params))
    min_eig = float(eigs.min())
    if min_eig < -1e-7 * max(float(np.abs(eigs).max()), 1e-12):  # below the LMI solver's tolerance
        notes.append(f"the estimate is not physically consistent (pseudo-inertia eigenvalue {min_eig:.3g}); "
                     "use --method lmi")
    t_used = t[keep]
    return Identification(
        payload=payload, params=fit.params, method=p.method, condition_number=cond,
        min_eig_pseudo_inertia=min_eig, param_std_ols=param_std, std=std,
        uncertainty_method=uncertainty_method,
        heldout_rms_before=rms(before), heldout_rms_after=rms(after), heldout_group_rms=group_rms,
        n_samples_fit=n_fit, n_samples_heldout=int(before.shape[0]),
        window=(float(t_used[0]), float(t_used[-1])), rows=rows,
        biases=_bias_values(robot, rows, fit, names),
        selection=selection, notes=tuple(notes), explained_share=explained,
        links=holder if len(holder) > 1 else (),
    )
