"""Payload identification: the ten inertial parameters of a rigid body fixed on a link, from δE.

``identify_dataset`` is what ``vskin identify`` runs. Underneath, pure functions over arrays,
one module per concept (docs/identify.md): ``series`` (what a dataset gives: untared δE,
kinematic accelerations, bias columns), ``filters`` ("filter both sides", low-pass),
``regressor`` (``J_Lᵀ Y_L``), ``fit`` (OLS, WLS, LMI with sensor biases), ``uncertainty``
(covariance, block bootstrap), ``selection`` (which link), ``detect`` (payload segments of a
log), ``excitation`` (what motion would help), ``identification`` (the whole fit and its
checks), ``segments`` (each payload segment against the log's free stretches), ``baseline``
(a log without the payload) and ``document`` (``payload.toml``);
``joints`` fits joint friction and torque constants (``vskin identify --joints``). The inertia
maths is ``virtualskin.models.inertia``.
"""

from virtualskin.models.inertia import (
    PARAM_NAMES,
    Payload,
    inertia_about_origin,
    inertia_matrix,
    inertia_vector,
    inertial_from_params,
    is_physically_consistent,
    params_from_inertial,
    pseudo_inertia,
)
from virtualskin.pipeline.identify.baseline import (
    correct_accelerometer_bias,
    subtract_baseline,
    subtract_baseline_debiased,
)
from virtualskin.pipeline.identify.detect import (
    Detection,
    DetectParams,
    Segment,
    detect_segments,
    world_load,
)
from virtualskin.pipeline.identify.document import (
    identification_document,
    payload_errors,
    segments_document,
    to_toml,
    urdf_snippet,
    write_document,
)
from virtualskin.pipeline.identify.excitation import excitation_hint, weak_parameters
from virtualskin.pipeline.identify.filters import (
    convolve_time,
    decimated_kernel,
    derivative_kernel,
    kernel_consistent,
    lowpass,
)
from virtualskin.pipeline.identify.fit import (
    METHODS,
    BoundingBox,
    Fit,
    LmiProblem,
    Method,
    column_scale,
    condition_number,
    fit_payload,
    group_weights,
    orthonormal_basis,
    project_out,
    solve_lmi,
    solve_ols,
)
from virtualskin.pipeline.identify.identification import (
    ACCEL_BIAS_PASSES,
    ACCEL_BIAS_TOL,
    Identification,
    IdentifyParams,
    RefusedError,
    accelerometer_bias,
    identify_once,
    identify_payload,
)
from virtualskin.pipeline.identify.joints import (
    SUPPORTS,
    JointFit,
    JointIdentifyParams,
    JointIdentifyResult,
    JointSeries,
    fit_joints,
    free_rows,
    identify_joints_dataset,
    joint_series,
    support_of,
    truth_joints,
)
from virtualskin.pipeline.identify.regressor import (
    REGRESSOR_RATE_HZ,
    LinkRegressor,
    link_regressors,
    link_rows,
    payload_generalized_force,
    prepared_regressor,
    row_groups,
    weight_groups,
)
from virtualskin.pipeline.identify.run import (
    IdentifyResult,
    Window,
    identify_dataset,
    resolve_window,
    truth_payload,
)
from virtualskin.pipeline.identify.segments import (
    SegmentIdentification,
    SegmentRun,
    identify_segment,
    identify_segments,
    posture_corrected,
    segment_window,
)
from virtualskin.pipeline.identify.selection import LinkSelection, select_link
from virtualskin.pipeline.identify.series import (
    IMU_BIAS_NAMES,
    ResidualSeries,
    acceleration_kernel,
    accelerometer_response,
    bias_columns,
    residual_series,
)
from virtualskin.pipeline.identify.uncertainty import (
    block_statistics,
    bootstrap_params,
    delta_method_std,
    derived_quantities,
    ols_covariance,
    time_blocks,
)

__all__ = [
    "ACCEL_BIAS_PASSES", "ACCEL_BIAS_TOL", "IMU_BIAS_NAMES", "METHODS", "PARAM_NAMES", "REGRESSOR_RATE_HZ",
    "SUPPORTS", "BoundingBox", "DetectParams", "Detection", "Fit", "Identification", "IdentifyParams",
    "IdentifyResult", "JointFit",
    "JointIdentifyParams", "JointIdentifyResult", "JointSeries", "LinkRegressor", "LinkSelection",
    "LmiProblem", "Method", "Payload", "RefusedError", "ResidualSeries", "Segment",
    "SegmentIdentification", "SegmentRun", "Window", "acceleration_kernel",
    "accelerometer_bias", "accelerometer_response", "bias_columns", "block_statistics", "bootstrap_params",
    "column_scale", "condition_number", "convolve_time", "correct_accelerometer_bias", "decimated_kernel",
    "delta_method_std", "derivative_kernel", "derived_quantities", "detect_segments", "excitation_hint",
    "fit_joints",
    "fit_payload", "free_rows", "group_weights", "identification_document", "identify_dataset",
    "identify_joints_dataset", "identify_once", "identify_payload", "identify_segment",
    "identify_segments", "inertia_about_origin",
    "inertia_matrix", "inertia_vector", "inertial_from_params", "is_physically_consistent", "joint_series",
    "kernel_consistent", "link_regressors", "link_rows", "lowpass", "ols_covariance", "orthonormal_basis",
    "params_from_inertial", "payload_errors", "payload_generalized_force", "posture_corrected",
    "prepared_regressor",
    "project_out", "pseudo_inertia", "residual_series", "resolve_window", "row_groups", "segment_window",
    "segments_document", "select_link",
    "solve_lmi", "solve_ols", "subtract_baseline", "subtract_baseline_debiased", "support_of",
    "time_blocks", "to_toml", "truth_joints", "truth_payload", "urdf_snippet", "weak_parameters",
    "weight_groups", "world_load", "write_document",
]
