"""``/truth/contacts`` into ``truth.<k>.*`` columns: exact values by slot, K, old logs, bad JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from virtualskin.cli import main
from virtualskin.data import schema
from virtualskin.data.convert import convert_log
from virtualskin.data.dataset import load_dataset
from virtualskin.data.logs import LogWriter
from virtualskin.errors import DataError
from virtualskin.models.robot import RobotModel

T0_NS = 1_767_225_600 * 10**9
PERIOD_NS = 10_000_000
"""100 Hz."""


def _contact(slot: int, link: str, k: float) -> dict[str, Any]:
    return {"slot": slot, "link": link, "force": [k, -2.0 * k, 0.5], "point": [0.1, k, 1.0]}


CONTACTS: list[list[dict[str, Any]]] = [
    [], [],
    [_contact(0, "torso_link", 1.0)],
    [_contact(0, "torso_link", 2.0), _contact(2, "left_elbow_link", 3.0)],
    [_contact(2, "left_elbow_link", 4.0), _contact(1, "right_elbow_link", 5.0)],
    [_contact(1, "right_elbow_link", 6.0)],
    [], [],
]
"""Per sample: the contacts of one ``/truth/contacts`` message (slots 0..2: K = 3)."""


def write_log(path: Path, joints: tuple[str, ...], contacts: list[Any] | None) -> Path:
    """A minimal g1 log (joint states, both feet, IMU; 100 Hz) with ``/truth/contacts``
    holding ``contacts`` per sample (a str is written as is; None: no such topic)."""
    n = len(contacts) if contacts is not None else len(CONTACTS)
    with LogWriter(path, overwrite=True) as log:
        for i in range(n):
            ns = T0_NS + i * PERIOD_NS
            header = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""}
            zeros = [0.0] * len(joints)
            log.write("/joint_states", "sensor_msgs/msg/JointState", ns, {
                "header": header, "name": list(joints), "position": zeros,
                "velocity": zeros, "effort": zeros})
            for foot in ("left_foot", "right_foot"):
                log.write(f"/ft/{foot}", "geometry_msgs/msg/WrenchStamped", ns, {
                    "header": header, "wrench": {"force": (0.0, 0.0, 170.0),
                                                 "torque": (0.0, 0.0, 0.0)}})
            log.write("/imu", "sensor_msgs/msg/Imu", ns, {
                "header": header, "orientation": (0.0, 0.0, 0.0, 1.0),
                "angular_velocity": (0.0, 0.0, 0.0), "linear_acceleration": (0.0, 0.0, 9.81)})
            if contacts is not None:
                entry = contacts[i]
                text = entry if isinstance(entry, str) else json.dumps({"contacts": entry})
                log.write("/truth/contacts", "std_msgs/msg/String", ns, {"data": text})
    return path


def test_contacts_become_columns_by_slot(g1: RobotModel, tmp_path: Path) -> None:
    log = write_log(tmp_path / "c.mcap", g1.joint_names, CONTACTS)
    s = load_dataset(convert_log(log, g1, tmp_path / "ds").path, log=None).signals
    assert schema.truth_contact_slots(s.columns) == 3
    assert len(s) == len(CONTACTS)
    for i, contacts in enumerate(CONTACTS):
        by_slot = {c["slot"]: c for c in contacts}
        for k in range(3):
            fx, fy, fz, px, py, pz, link = schema.truth_contact_columns(k)
            row = s.iloc[i]
            if k in by_slot:
                assert row[link] == by_slot[k]["link"]
                assert [row[fx], row[fy], row[fz]] == by_slot[k]["force"]
                assert [row[px], row[py], row[pz]] == by_slot[k]["point"]
            else:
                assert row[link] == "" and row[fx] == row[fy] == row[fz] == 0.0
                assert np.isnan([row[px], row[py], row[pz]]).all()


def test_fewer_slots_and_no_topic(g1: RobotModel, tmp_path: Path) -> None:
    """K is the most slots the log uses (at least 1 with the topic, even with no contact);
    a log without the topic has no ``truth.<k>`` column."""
    single = [[], [_contact(0, "torso_link", 1.0)], []]
    none = [[], []]
    for name, contacts, slots in (("one", single, 1), ("none", none, 1), ("old", None, 0)):
        log = write_log(tmp_path / f"{name}.mcap", g1.joint_names, contacts)
        s = load_dataset(convert_log(log, g1, tmp_path / name).path, log=None).signals
        assert schema.truth_contact_slots(s.columns) == slots, name
        assert not [c for c in s.columns if c.startswith("truth.")
                    and c.split(".")[1].isdigit() and int(c.split(".")[1]) >= slots], name


BAD = {
    "not JSON": "{contacts: [",
    "no list": json.dumps({"contact": []}),
    "slot": json.dumps({"contacts": [_contact(-1, "torso_link", 1.0)]}),
    "slot used twice": json.dumps({"contacts": [_contact(0, "torso_link", 1.0),
                                                _contact(0, "pelvis", 1.0)]}),
    "force": json.dumps({"contacts": [{**_contact(0, "torso_link", 1.0), "force": [1, 2]}]}),
    "link": json.dumps({"contacts": [{**_contact(0, "torso_link", 1.0), "link": ""}]}),
}


@pytest.mark.parametrize("problem", list(BAD))
def test_bad_contacts_message_is_one_error_naming_topic_and_time(
        g1: RobotModel, tmp_path: Path, problem: str) -> None:
    contacts: list[Any] = [[], [], [], BAD[problem], []]
    log = write_log(tmp_path / "bad.mcap", g1.joint_names, contacts)
    out = tmp_path / "ds"
    with pytest.raises(DataError) as err:
        convert_log(log, g1, out)
    message = str(err.value)
    assert "/truth/contacts" in message and f"log time {T0_NS + 3 * PERIOD_NS} ns" in message
    assert "t = 0.030 s" in message and '"contacts": [{"slot": k' in message
    assert not out.exists()
    result = CliRunner().invoke(main, ["convert", str(log), "--robot", "g1", "-o", str(out)])
    assert result.exit_code == 1
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "/truth/contacts" in lines[0]


def test_dataset_truth_contacts_by_slot_and_from_the_single_truth(g1: RobotModel,
                                                                   tmp_path: Path) -> None:
    """``Dataset.truth_contacts``: the slots as converted; an old log's single truth (the
    synthetic push) as one slot."""
    from virtualskin.pipeline.experiments.synthetic_log import (
        PUSH_FORCE,
        PUSH_LINK,
        PUSH_POINT,
        write_synthetic_log,
    )

    log = write_log(tmp_path / "c.mcap", g1.joint_names, CONTACTS)
    truth = load_dataset(convert_log(log, g1, tmp_path / "ds").path, log=None).truth_contacts()
    assert truth.slots == 3 and truth.force.shape == (len(CONTACTS), 3, 3)
    assert list(truth.link[4]) == ["", "right_elbow_link", "left_elbow_link"]
    np.testing.assert_array_equal(truth.force[4, 2], _contact(2, "", 4.0)["force"])
    assert np.isnan(truth.point[4, 0]).all() and not truth.force[4, 0].any()
    old = write_synthetic_log(tmp_path / "old.mcap", g1.joint_names, seconds=2.5)
    single = load_dataset(convert_log(old, g1, tmp_path / "old").path, log=None).truth_contacts()
    assert single.slots == 1
    pushing = single.link[:, 0] == PUSH_LINK
    assert 0 < pushing.sum() < len(pushing) and set(single.link[~pushing, 0]) == {""}
    np.testing.assert_array_equal(single.force[pushing, 0], np.tile(PUSH_FORCE, (pushing.sum(), 1)))
    np.testing.assert_array_equal(single.point[pushing, 0], np.tile(PUSH_POINT, (pushing.sum(), 1)))


def test_a_truth_link_column_of_numbers_is_refused(g1: RobotModel, tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from virtualskin.data.dataset import CHECKSUMS, table_checksums

    ds = convert_log(write_log(tmp_path / "c.mcap", g1.joint_names, CONTACTS), g1,
                     tmp_path / "ds").path
    signals = ds / schema.SIGNALS_FILE
    table = pq.read_table(signals)
    column = schema.truth_contact_columns(1)[-1]
    table = table.set_column(table.schema.get_field_index(column), column,
                             pa.array(np.zeros(table.num_rows)))
    pq.write_table(table, signals)
    meta = json.loads((ds / schema.META_FILE).read_text())
    meta[CHECKSUMS] = table_checksums(ds)
    (ds / schema.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(DataError, match=f"column {column} is float64, not strings"):
        load_dataset(ds, log=None)
