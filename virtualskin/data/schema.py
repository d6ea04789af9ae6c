"""The names of a dataset, once: its files, its signals columns, its estimates and events tables.

A dataset is a folder (docs/dataset.md)::

    DATASET/signals.parquet              one row per sample on the reference clock (SIGNALS)
    DATASET/meta.json                    what the conversion did (docs/dataset.md, "meta.json")
    DATASET/estimates-<label>.parquet    one row per sample of an estimate (ESTIMATES_COLUMNS)
    DATASET/events-<label>.parquet       one row per contact event (EVENTS_COLUMNS)
    DATASET/estimates-<label>.json       the estimate's stage parameters, cache keys, warnings
    DATASET/metrics-<label>.json         the estimate against the simulation truth
    DATASET/cache/                       the stages' cached artifacts

``<label>`` is the estimator variant, or ``<name>-<variant>`` (``vskin estimate --name``);
every label obeys ``LABEL_RULE`` (``check_label``), so that each artifact is one file of the
dataset folder and no label reaches outside it.

Signals columns, all float64 except ``stamp_ns`` (int64) and ``truth.link`` (string):

- ``t`` [s]: time since the first row; ``stamp_ns`` [ns]: ROS time of the row.
- ``q.<joint>`` [rad], ``dq.<joint>`` [rad/s], ``tau.<joint>`` [N·m] (measured torque), one
  per model joint, in model order (``joint_columns``).
- ``ft.<sensor>.fx fy fz`` [N], ``.tx ty tz`` [N·m]: F/T sensor wrench in the sensor frame,
  about its origin, as logged (the config's ``sign`` is applied by the estimator)
  (``ft_columns``).
- ``imu.ax ay az`` [m/s²] proper acceleration and ``imu.wx wy wz`` [rad/s] angular velocity,
  sensor frame; ``imu.qw qx qy qz`` orientation quaternion w x y z (``IMU_COLUMNS``).
- ``base.px py pz`` [m] and ``base.qw qx qy qz`` in the odometry frame, ``base.vx vy vz``
  [m/s] and ``base.wx wy wz`` [rad/s] in the base frame, as nav_msgs/Odometry
  (``BASE_COLUMNS``); optional.
- simulation truth, optional: ``truth.base.*`` as ``base.*``; ``truth.fx fy fz`` [N] the
  external force, world frame (0 without a force); ``truth.px py pz`` [m] its point, world
  frame (NaN without a force); ``truth.link`` the link it acts on (``""`` without).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from virtualskin.errors import DataError

if TYPE_CHECKING:
    import pandas as pd

DATASET_FORMAT = "virtualskin-dataset"
"""``meta.json["format"]`` of every dataset."""

DATASET_FORMAT_VERSION = 1
"""``meta.json["format_version"]``: bump when a dataset written before cannot be read."""

# =========================================================================== files
SIGNALS_FILE = "signals.parquet"
META_FILE = "meta.json"
CACHE_DIR = "cache"
"""Folder of the stages' cached artifacts inside a dataset."""

ESTIMATES_PREFIX, EVENTS_PREFIX, METRICS_PREFIX = "estimates-", "events-", "metrics-"

LABEL_RULE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
"""A label: a letter or digit, then letters, digits, ``_``, ``.`` or ``-``, at most 100
characters, and no ``..``. No separator, no leading dot: the four files of a label
(estimates, events, parameters, metrics: distinct prefixes and suffixes) are four names in
the dataset folder itself, and two labels never share one."""


def check_label(label: str) -> str:
    """``label`` when it obeys ``LABEL_RULE``; a ``DataError`` naming the rule otherwise
    (an empty label too: it would silently mean the default one)."""
    if label == "":
        raise DataError("label '' is empty: a label starts with a letter or digit and holds "
                        "only letters, digits, '_', '.' and '-' (no '..', no '/', at most 100 "
                        "characters)")
    if not isinstance(label, str) or LABEL_RULE.fullmatch(label) is None or ".." in label:
        raise DataError(f"label {label!r} is not allowed: a label starts with a letter or "
                        "digit and holds only letters, digits, '_', '.' and '-' (no '..', "
                        "no '/', at most 100 characters)")
    return label


def estimates_path(directory: str | Path, label: str) -> Path:
    """``DIRECTORY/estimates-<label>.parquet``: the per-sample estimates table."""
    return Path(directory) / f"{ESTIMATES_PREFIX}{check_label(label)}.parquet"


def events_path(directory: str | Path, label: str) -> Path:
    """``DIRECTORY/events-<label>.parquet``: the contact events table."""
    return Path(directory) / f"{EVENTS_PREFIX}{check_label(label)}.parquet"


def params_path(directory: str | Path, label: str) -> Path:
    """``DIRECTORY/estimates-<label>.json``: parameters, cache keys and warnings of an estimate."""
    return Path(directory) / f"{ESTIMATES_PREFIX}{check_label(label)}.json"


def metrics_path(directory: str | Path, label: str) -> Path:
    """``DIRECTORY/metrics-<label>.json``: an estimate's metrics against the truth."""
    return Path(directory) / f"{METRICS_PREFIX}{check_label(label)}.json"


def estimate_labels(directory: str | Path) -> list[str]:
    """Labels of the ``estimates-<label>.parquet`` files in ``directory``, sorted (files
    whose label breaks ``LABEL_RULE`` are not estimates of virtualskin's)."""
    suffix = ".parquet"
    labels = (p.name[len(ESTIMATES_PREFIX):-len(suffix)]
              for p in Path(directory).glob(f"{ESTIMATES_PREFIX}*{suffix}"))
    return sorted(label for label in labels
                  if LABEL_RULE.fullmatch(label) is not None and ".." not in label)


# =========================================================================== signals
TIME = "t"
"""[s] time since the first row (``t[0] == 0``)."""

STAMP = "stamp_ns"
"""[ns] ROS time of each row (int64)."""

JOINT_KINDS: tuple[str, ...] = ("q", "dq", "tau")
"""Joint column kinds: position [rad], velocity [rad/s], measured torque [N·m]."""

FT_AXES: tuple[str, ...] = ("fx", "fy", "fz", "tx", "ty", "tz")
"""Axes of an F/T wrench: force [N] then torque [N·m], sensor frame."""

IMU_AXES: tuple[str, ...] = ("ax", "ay", "az", "wx", "wy", "wz", "qw", "qx", "qy", "qz")
"""Axes of the IMU: proper acceleration [m/s²], angular velocity [rad/s], quaternion w x y z."""

BASE_AXES: tuple[str, ...] = ("px", "py", "pz", "qw", "qx", "qy", "qz",
                              "vx", "vy", "vz", "wx", "wy", "wz")
"""Axes of base odometry: position [m] and quaternion w x y z (odometry frame), linear
[m/s] and angular [rad/s] velocity (base frame)."""

IMU_COLUMNS: tuple[str, ...] = tuple(f"imu.{a}" for a in IMU_AXES)
BASE_COLUMNS: tuple[str, ...] = tuple(f"base.{a}" for a in BASE_AXES)
TRUTH_BASE_COLUMNS: tuple[str, ...] = tuple(f"truth.base.{a}" for a in BASE_AXES)
TRUTH_FORCE_COLUMNS: tuple[str, ...] = ("truth.fx", "truth.fy", "truth.fz")
"""[N] true external force, world frame; 0 without a force."""
TRUTH_POINT_COLUMNS: tuple[str, ...] = ("truth.px", "truth.py", "truth.pz")
"""[m] true contact point, world frame; NaN without a force."""
TRUTH_LINK = "truth.link"
"""The link the true force acts on; ``""`` without a force (string column)."""
TRUTH_PREFIX = "truth."

MAX_CONTACTS = 3
"""The most simultaneous contacts the estimator separates (``ContactsParams.max_contacts``)."""

TRUTH_CONTACT_AXES: tuple[str, ...] = ("fx", "fy", "fz", "px", "py", "pz", "link")
"""Axes of one true contact: force [N] and point [m], world frame, and its link."""


def truth_contact_columns(slot: int) -> tuple[str, ...]:
    """``truth.<slot>.fx fy fz px py pz link``: the true contact in ``slot`` (from
    ``/truth/contacts``; force 0, point NaN and link ``""`` while the slot is empty)."""
    return tuple(f"truth.{slot}.{a}" for a in TRUTH_CONTACT_AXES)


def truth_contact_slots(columns: Sequence[str]) -> int:
    """How many ``truth.<k>.*`` contact slots a table's ``columns`` hold (0: none)."""
    return _slot_count(columns, truth_contact_columns)


class SlotColumns(NamedTuple):
    """The columns of one contact slot of a table: its link, force [N] and point [m]."""

    link: str
    force: tuple[str, ...]
    point: tuple[str, ...]


def truth_slot_columns(columns: Sequence[str]) -> list[SlotColumns]:
    """The columns of each true contact slot of a signals table (``truth.<k>.*``); a table
    without them (a log without ``/truth/contacts``) has its single truth as one slot."""
    slots = truth_contact_slots(columns)
    if not slots:
        return [SlotColumns(TRUTH_LINK, TRUTH_FORCE_COLUMNS, TRUTH_POINT_COLUMNS)]
    return [SlotColumns(c[6], c[0:3], c[3:6])  # fx fy fz px py pz link
            for c in map(truth_contact_columns, range(slots))]


def _slot_count(columns: Sequence[str], columns_of: Callable[[int], tuple[str, ...]]) -> int:
    """How many consecutive slots 0, 1, ... have every column ``columns_of(k)`` in ``columns``."""
    names = set(columns)
    slots = 0
    while all(c in names for c in columns_of(slots)):
        slots += 1
    return slots


def joint_columns(kind: str, joints: Sequence[str]) -> tuple[str, ...]:
    """``kind.<joint>`` for each of ``joints`` in their order (kind: ``q``, ``dq``, ``tau``)."""
    if kind not in JOINT_KINDS:
        raise DataError(f"joint column kind '{kind}' does not exist; kinds: "
                        + ", ".join(JOINT_KINDS))
    return tuple(f"{kind}.{j}" for j in joints)


def ft_columns(sensor: str) -> tuple[str, ...]:
    """``ft.<sensor>.fx fy fz tx ty tz`` of one F/T sensor."""
    return tuple(f"ft.{sensor}.{a}" for a in FT_AXES)


def required_columns(joints: Sequence[str], ft_sensors: Sequence[str]) -> list[str]:
    """Columns every dataset has: time, stamp, joints (``q dq tau``), F/T sensors, IMU."""
    columns = [TIME, STAMP]
    for kind in JOINT_KINDS:
        columns.extend(joint_columns(kind, joints))
    for sensor in ft_sensors:
        columns.extend(ft_columns(sensor))
    columns.extend(IMU_COLUMNS)
    return columns


# =========================================================================== estimates
ESTIMATES_COLUMNS: tuple[str, ...] = (
    "t", "fx", "fy", "fz", "link", "px", "py", "pz", "lx", "ly", "lz", "link_raw", "cost",
    "margin", "contact", "mx", "my", "mz", "runner_up", "cost_link")
"""Columns of ``estimates-<label>.parquet``, in order, one row per sample:

``t`` [s]; ``fx fy fz`` [N] the ungated force, world frame; ``link`` the tracked link (""
when no contact); ``px py pz`` [m] the point on the tracked link, world frame; ``lx ly lz``
[m] the same point in that link's frame; ``link_raw`` and ``runner_up`` the single-sample
best and second links; ``cost`` [m] the best link's cost; ``margin`` [m] runner-up cost −
best; ``contact`` (bool); ``mx my mz`` [N·m] the residual moment about the point, world
frame; ``cost_link`` [m] the tracked link's cost. Point, moment and ``cost_link`` are NaN
outside contacts.
"""

CONTACT_COUNT = "contacts"
"""Estimates column (int64): the tracked number of contacts at each sample (0 outside
contacts)."""

CONTACT_AXES: tuple[str, ...] = ("link", "fx", "fy", "fz", "px", "py", "pz")
"""Axes of one estimated contact: its link, force [N] and point [m], world frame."""


def contact_columns(slot: int) -> tuple[str, ...]:
    """``c<slot>.link fx fy fz px py pz``: the estimated contact in ``slot`` (link ``""``,
    force and point NaN while the slot is empty)."""
    return tuple(f"c{slot}.{a}" for a in CONTACT_AXES)


def contact_slots(columns: Sequence[str]) -> int:
    """How many ``c<k>.*`` contact slots an estimates table's ``columns`` hold (0: none)."""
    return _slot_count(columns, contact_columns)


def estimate_slot_columns(columns: Sequence[str]) -> list[SlotColumns]:
    """The columns of each estimated contact slot of an estimates table (``c<k>.*``); a
    table without them has its tracked ``link``, total ``fx fy fz`` and ``px py pz`` as one
    slot."""
    slots = contact_slots(columns)
    if not slots:
        return [SlotColumns("link", ESTIMATE_FORCE_COLUMNS, ESTIMATE_POINT_COLUMNS)]
    return [SlotColumns(c[0], c[1:4], c[4:7])  # link fx fy fz px py pz
            for c in map(contact_columns, range(slots))]


def estimates_columns(slots: int) -> tuple[str, ...]:
    """Columns of an estimates table with ``slots`` contact slots: ``ESTIMATES_COLUMNS``,
    then ``contacts``, then ``c0.*``, ``c1.*``, ... (``contact_columns``)."""
    return (*ESTIMATES_COLUMNS, CONTACT_COUNT,
            *(c for k in range(slots) for c in contact_columns(k)))


ESTIMATE_FORCE_COLUMNS: tuple[str, ...] = ("fx", "fy", "fz")
ESTIMATE_POINT_COLUMNS: tuple[str, ...] = ("px", "py", "pz")
ESTIMATE_POINT_LINK_COLUMNS: tuple[str, ...] = ("lx", "ly", "lz")
ESTIMATE_MOMENT_COLUMNS: tuple[str, ...] = ("mx", "my", "mz")

# =========================================================================== events
EVENTS_COLUMNS: tuple[str, ...] = (
    "start", "end", "duration", "link", "fx", "fy", "fz", "force_mean_n",
    "px", "py", "pz", "lx", "ly", "lz", "cost_mean", "samples",
    "stance", "force_std_n", "unobservable", "candidates",
    "link_probability", "runner_up", "runner_up_probability", "ambiguous", "link_set",
    "slot", "partners", "kind")
"""Columns of ``events-<label>.parquet``, in order, one row per contact event (a maximal
run of samples in which one link is among the tracked contacts; events overlap in time when
several contacts do, and are ordered by ``start``, then ``slot``):

``start``, ``end`` [s] first and last sample times; ``duration`` [s]; ``link`` (string);
``fx fy fz`` [N] mean force, world frame; ``force_mean_n`` [N] mean |F|; ``px py pz`` [m]
mean point, world frame; ``lx ly lz`` [m] mean point, link frame; ``cost_mean`` [m] mean
cost of that link; ``samples`` (int64) the samples of the event; ``stance`` (string) the
contacts in stance the event was estimated under, joined by ``+`` in the config's order
(``left_foot+right_foot``, ``left_foot``, ``""`` for none; the majority over the event);
``force_std_n`` [N] 1σ of the event's mean force ``(fx, fy, fz)`` as a vector norm (the
root of its covariance's trace: the white part averaged over the event's effective
samples, the friction band not averaged), so ``|mean − true| ≤ 2 force_std_n`` is the 2σ
check; ``unobservable`` (bool) the event's link cannot be told apart from others;
``candidates`` (string) the links that explain it as well, ``;``-joined (``""`` when
observable); ``link_probability`` [0, 1] the posterior probability of ``link`` among the
searched links (uniform prior, the evidence of the event's samples counted with their
effective number; NaN when the event has no link); ``runner_up`` (string) the second most
probable link (``""`` if none); ``runner_up_probability`` its posterior (NaN if none);
``ambiguous`` (bool) ``link_probability`` below the track's ``confidence``: the event says
"A or B" rather than one link; ``link_set`` (string) the smallest set of links, most
probable first and ``;``-joined, whose posteriors sum to at least ``confidence`` (just
``link`` when not ambiguous, ``""`` when no link). ``link`` stays the most probable link.
``slot`` (int64) the contact slot ``k`` of the estimates table's ``c<k>.*`` columns that the
event holds for its whole life; ``partners`` (string) the links of the other events
overlapping it in time, ``;``-joined in order of their start (``""`` if none). For an event
with partners, ``fx fy fz``, ``force_mean_n`` and the points are that contact's own, and
the posterior columns also weigh the multi-contact hypotheses (docs/several-contacts.md,
"Tracking"): a pair the Jacobians cannot separate, or a near-tied rival set, makes its
events ``ambiguous`` with ``link_set`` naming the alternatives.
``kind`` (string, ``EVENT_KINDS``) ``"contact"``, or ``"payload"`` for a load the track
judged carried rather than pressed (long, steady, along gravity: ``TrackParams``, docs/
estimator-locate.md, "Payload events"); the estimates table's samples of a payload event
report no contact (``contact`` False, ``link`` and the ``c<k>.link`` slots ``""``) and keep
the force ``fx fy fz``.
Tables written before the posterior columns existed lack them; readers take them as NaN,
``""``, NaN, False and the link; tables written before ``slot`` and ``partners`` take 0 and
``""``, before ``kind`` ``"contact"`` (``with_event_defaults``).
"""

EVENT_KINDS: tuple[str, ...] = ("contact", "payload")
"""The values of the events' ``kind`` column."""

EVENTS_POSTERIOR_COLUMNS: tuple[str, ...] = (
    "link_probability", "runner_up", "runner_up_probability", "ambiguous", "link_set")
"""The events' posterior columns (five of ``EVENTS_COLUMNS``, before the contact columns)."""

EVENTS_CONTACT_COLUMNS: tuple[str, ...] = ("slot", "partners")
"""The events' columns of several contacts (after the posterior columns)."""

EVENTS_KIND = "kind"
"""The events' column of what an event is (``EVENT_KINDS``; the last of ``EVENTS_COLUMNS``)."""

EVENTS_DEFAULTS: dict[str, Any] = {
    "link_probability": float("nan"), "runner_up": "", "runner_up_probability": float("nan"),
    "ambiguous": False, "slot": 0, "partners": "", EVENTS_KIND: "contact"}
"""The value a reader takes for a posterior, contact or kind column that an older events
table lacks (``link_set``: the event's link)."""


def with_event_defaults(events: pd.DataFrame) -> pd.DataFrame:
    """``events`` with each posterior, contact or kind column that an older table lacks
    added at its default (``EVENTS_DEFAULTS``, ``link_set`` the link; ``slot`` int64,
    ``partners`` and ``kind`` strings), the columns in ``EVENTS_COLUMNS`` order (others
    after them); a table that has them all is returned as is."""
    missing = [c for c in (*EVENTS_POSTERIOR_COLUMNS, *EVENTS_CONTACT_COLUMNS, EVENTS_KIND)
               if c not in events.columns]
    if not missing:
        return events
    out = events.copy()
    for name in missing:
        out[name] = (out["link"].fillna("").astype(str) if name == "link_set"
                     else EVENTS_DEFAULTS[name])
    if "slot" in missing:
        out["slot"] = out["slot"].astype("int64")
    for name in ("partners", EVENTS_KIND):
        if name in missing:
            out[name] = out[name].astype(str)
    known = [c for c in EVENTS_COLUMNS if c in out.columns]
    return out[known + [c for c in out.columns if c not in set(known)]]
