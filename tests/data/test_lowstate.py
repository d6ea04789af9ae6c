"""Unitree LowState logs: the shipped unitree_hg definitions, byte-for-byte against rosbags,
the built-in LowState map of g1-stock in every format, the mode checks, the tick clock."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from virtualskin.cli import main
from virtualskin.data import load_dataset
from virtualskin.data.convert import convert_log
from virtualskin.data.layout import LayoutDecoder, expand_path, leaf_layout
from virtualskin.data.logs import LogWriter, open_log
from virtualskin.data.messages import dict_to_message, reference_typestore
from virtualskin.data.topicmap import parse_path
from virtualskin.data.vendor import check_definition, vendor_types
from virtualskin.errors import DataError

LOWSTATE = "unitree_hg/msg/LowState"
N, PERIOD_NS, T0 = 300, 2_000_000, 7_000_000_000
SEP = "=" * 80


def lowstate(k: int, mode_pr: int = 0, mode_machine: int = 5, tick: int | None = None
             ) -> dict[str, Any]:
    """Message k of a smooth motion: motor i at q = 0.01 i + t (float32 values)."""
    t = k * PERIOD_NS / 1e9
    half = 0.2 * t
    return {
        "version": [1, 2], "mode_pr": mode_pr, "mode_machine": mode_machine,
        "tick": 1000 + 2 * k if tick is None else tick,
        "imu_state": {"quaternion": [np.cos(half), 0.0, 0.0, np.sin(half)],
                      "gyroscope": [0.1, -0.2, 0.4], "accelerometer": [0.3, 0.0, 9.8 + t],
                      "rpy": [0.0, 0.0, 0.4 * t], "temperature": 41},
        "motor_state": [{"mode": 1, "q": 0.01 * i + t, "dq": 1.0 + 0.001 * i,
                         "ddq": 0.5, "tau_est": -0.5 * i + t, "temperature": [30, 31],
                         "vol": 24.0, "motorstate": 0} for i in range(35)],
        "crc": 12345,
    }


def write_log(path: Path, messages: list[dict[str, Any]], topic: str = "/lowstate",
              jitter_ns: np.ndarray | None = None, **options: Any) -> Path:
    with LogWriter(path, **options) as writer:
        for k, msg in enumerate(messages):
            extra = 0 if jitter_ns is None else int(jitter_ns[k])
            writer.write(topic, LOWSTATE, T0 + k * PERIOD_NS + extra, msg)
    return path


@pytest.fixture(scope="module")
def stock_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lowstate")
    messages = [lowstate(k) for k in range(N)]
    return {
        "mcap": write_log(root / "ls.mcap", messages),
        "sqlite3": write_log(root / "ls_sqlite", messages, format="rosbag2", storage="sqlite3"),
        "bag": write_log(root / "ls.bag", messages),
    }


# ------------------------------------------------------------------ definitions, bytes
@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
def test_shipped_types_are_in_the_reference_typestore(encoding):
    store = reference_typestore(encoding)
    for msgtype in ("LowState", "MotorState", "IMUState", "LowCmd", "MotorCmd"):
        assert f"unitree_hg/msg/{msgtype}" in store.fielddefs
    fields = dict(store.fielddefs[LOWSTATE][1])
    assert fields["motor_state"][1] == ((2, "unitree_hg/msg/MotorState"), 35)


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
def test_layout_reads_what_rosbags_serialized(encoding):
    """Bytes serialized by rosbags from the definition, read by virtualskin's layout decoder."""
    store = reference_typestore(encoding)
    msg = dict_to_message(store, LOWSTATE, lowstate(17, mode_machine=5))
    data = (store.serialize_cdr(msg, LOWSTATE) if encoding == "cdr"
            else store.serialize_ros1(msg, LOWSTATE))
    layout, size = leaf_layout(store, LOWSTATE, encoding)
    assert size == len(data)
    paths = [leaf for path in ("tick", "mode_machine", "imu_state.quaternion",
                               "motor_state[0:29].q", "motor_state[*].tau_est", "crc")
             for leaf in expand_path(store, LOWSTATE, parse_path(path))]
    values = LayoutDecoder(layout, size, paths, encoding)(data)
    back = (store.deserialize_cdr(data, LOWSTATE) if encoding == "cdr"
            else store.deserialize_ros1(data, LOWSTATE))
    expected = [back.tick, back.mode_machine, *back.imu_state.quaternion,
                *(m.q for m in back.motor_state[:29]), *(m.tau_est for m in back.motor_state),
                back.crc]
    assert values == [type(v)(e) for v, e in zip(values, expected, strict=True)]
    # every number of the type, not only those read
    every = list(layout)
    assert len(LayoutDecoder(layout, size, every, encoding)(data)) == len(every)


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3", "bag"])
def test_virtualskin_writes_the_bytes_rosbags_serializes(stock_logs, fmt):
    """A LowState written by virtualskin is rosbags' serialization of the same message, and
    rosbags' own reader decodes the log."""
    from rosbags.highlevel import AnyReader

    path = stock_logs[fmt]
    encoding = "ros1" if fmt == "bag" else "cdr"
    store = reference_typestore(encoding)
    with open_log(path) as log:
        raws = list(log.messages(["/lowstate"]))
    assert len(raws) == N
    msg = dict_to_message(store, LOWSTATE, lowstate(5))
    expected = (store.serialize_cdr(msg, LOWSTATE) if encoding == "cdr"
                else store.serialize_ros1(msg, LOWSTATE))
    assert bytes(raws[5].data) == bytes(expected)
    if fmt == "mcap":
        return  # AnyReader reads bags
    with AnyReader([path], default_typestore=store) as reader:
        connection = next(c for c in reader.connections if c.topic == "/lowstate")
        decoded = [reader.deserialize(raw, connection.msgtype)
                   for _, _, raw in reader.messages(connections=[connection])]
    assert decoded[5].motor_state[3].q == np.float32(0.03 + 5 * PERIOD_NS / 1e9)
    assert decoded[5].mode_machine == 5 and len(decoded) == N


# ------------------------------------------------------------------ g1-stock conversion
def test_g1_stock_converts_without_a_map_in_every_format(stock_logs, tmp_path):
    datasets = {fmt: load_dataset(convert_log(path, "g1-stock", tmp_path / fmt).path)
                for fmt, path in stock_logs.items()}
    ds = datasets["mcap"]
    assert len(ds.signals) == N
    t = ds.t
    f32 = np.float32
    index = np.arange(29)  # motor slot = URDF joint index
    np.testing.assert_array_equal(ds.joint_array("q"), (0.01 * index + t[:, None]).astype(f32))
    np.testing.assert_array_equal(ds.joint_array("tau"),
                                  (-0.5 * index + t[:, None]).astype(f32))
    imu = ds.imu_array()  # ax ay az wx wy wz qw qx qy qz
    np.testing.assert_array_equal(imu[:, 2], (9.8 + t).astype(f32))
    np.testing.assert_array_equal(imu[:, 3:6], np.tile(np.float32([0.1, -0.2, 0.4]), (N, 1)))
    np.testing.assert_allclose(imu[:, 6:], np.stack(
        [np.cos(0.2 * t), 0 * t, 0 * t, np.sin(0.2 * t)], 1), atol=1e-6)  # w x y z
    streams = ds.meta["streams"]
    assert streams["joints"]["decoder"] == streams["imu"]["decoder"] == "layout"
    assert streams["joints"]["stamp_source"] == "tick (fitted counter)"  # the config's time
    for fmt in ("sqlite3", "bag"):
        other = datasets[fmt].signals
        assert list(other.columns) == list(ds.signals.columns)
        np.testing.assert_allclose(other.to_numpy(float), ds.signals.to_numpy(float),
                                   atol=1e-6, rtol=0)


def test_lowstate_converts_through_the_cli(stock_logs, tmp_path):
    result = CliRunner().invoke(main, ["convert", str(stock_logs["mcap"]), "--robot",
                                       "g1-stock", "-o", str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "ds" / "signals.parquet").is_file()


def test_only_the_low_rate_copy_converts_with_a_warning(tmp_path):
    path = write_log(tmp_path / "lf.mcap", [lowstate(k) for k in range(50)],
                     topic="/lf/lowstate")
    result = convert_log(path, "g1-stock", tmp_path / "ds")
    assert result.rows == 50
    assert any("only the low-rate copy /lf/lowstate" in w for w in result.warnings), \
        result.warnings


# ------------------------------------------------------------------ bad input
def _one_error(log: Path, tmp_path: Path, *extra: str) -> str:
    result = CliRunner().invoke(main, ["convert", str(log), "--robot", "g1-stock", "-o",
                                       str(tmp_path / "out"), *extra])
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1, result.output
    assert lines[0].startswith("error: ")
    assert not (tmp_path / "out").exists()
    return lines[0]


@pytest.mark.parametrize(("field", "value", "words"), [
    ("mode_machine", 6, "mode_machine = 6 (g1_29dof_lock_waist_rev_1_0 (waist locked))"),
    ("mode_machine", 4, "mode_machine = 4 (g1_23dof_rev_1_0 (23 DoF))"),
    ("mode_pr", 1, "mode_pr = 1 (AB: the ankle and waist slots carry the parallel-linkage"),
])
def test_another_mode_is_refused_naming_the_field_and_value(tmp_path, field, value, words):
    messages = [lowstate(k) for k in range(40)]
    messages[25] = lowstate(25, **{field: value})
    line = _one_error(write_log(tmp_path / "bad.mcap", messages), tmp_path)
    assert words in line and f"requires {field} = " in line, line


GO_DEFINITION = f"""uint8[2] head
uint8 level_flag
uint32 tick
MotorState[20] motor_state
{SEP}
MSG: unitree_go/MotorState
uint8 mode
float32 q
float32 dq
float32 tau_est
"""


def _mcap_with_definition(path: Path, msgtype: str, definition: str,
                          messages: list[dict[str, Any]]) -> Path:
    from mcap_ros2.writer import Writer

    with path.open("wb") as stream:
        writer = Writer(stream)
        schema = writer.register_msgdef(msgtype, definition)
        for k, msg in enumerate(messages):
            writer.write_message("/lowstate", schema, msg, log_time=T0 + k * PERIOD_NS)
        writer.finish()
    return path


def test_a_go_lowstate_is_refused_naming_its_type(tmp_path):
    messages = [{"head": [0xFE, 0xEF], "level_flag": 0, "tick": k,
                 "motor_state": [{"mode": 1, "q": 0.0, "dq": 0.0, "tau_est": 0.0}] * 20}
                for k in range(10)]
    log = _mcap_with_definition(tmp_path / "go.mcap", "unitree_go/msg/LowState",
                                GO_DEFINITION, messages)
    line = _one_error(log, tmp_path)
    assert "holds unitree_go/msg/LowState (the LowState of Unitree's Go2, B2 and H1 (20 motor " \
           "slots)), not unitree_hg/msg/LowState" in line, line


def _hg_definition(motor_state: str) -> str:
    """The shipped definitions as one embedded text, with MotorState's body replaced."""
    files = Path(__file__).parents[2] / "virtualskin/data/logs/msgdefs/unitree_hg/msg"
    return ((files / "LowState.msg").read_text() + f"{SEP}\nMSG: unitree_hg/IMUState\n"
            + (files / "IMUState.msg").read_text() + f"{SEP}\nMSG: unitree_hg/MotorState\n"
            + motor_state)


def test_an_embedded_definition_missing_a_read_field_is_an_error(tmp_path):
    body = "uint8 mode\nfloat32 q\nfloat32 dq\nfloat32 ddq\nint16[2] temperature\n"
    messages = [lowstate(k) for k in range(10)]
    for msg in messages:
        for motor in msg["motor_state"]:
            motor.pop("tau_est")
            motor.pop("vol")
            motor.pop("motorstate")
    log = _mcap_with_definition(tmp_path / "x.mcap", LOWSTATE, _hg_definition(body), messages)
    line = _one_error(log, tmp_path)
    assert "unitree_hg/msg/MotorState has no field 'tau_est'" in line, line


def test_an_embedded_definition_mistyping_a_read_field_is_an_error():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types = dict(vendor_types())
    body = "uint8 mode\nfloat64 q\nfloat32 dq\nfloat32 ddq\nfloat32 tau_est\n"
    types.update(get_types_from_msg(body, "unitree_hg/msg/MotorState"))
    store.register(types)
    with pytest.raises(DataError, match=r"makes 'q' float64, not float32"):
        check_definition(store, LOWSTATE)


def test_other_differences_of_an_embedded_definition_are_a_warning(tmp_path):
    body = ("uint8 mode\nfloat32 q\nfloat32 dq\nfloat32 ddq\nfloat32 tau_est\n"
            "int16[2] temperature\nfloat32 vol\nuint32 motorstate\nuint32 lost\n")
    messages = [lowstate(k) for k in range(20)]
    for msg in messages:
        for motor in msg["motor_state"]:
            motor["lost"] = 3
    log = _mcap_with_definition(tmp_path / "y.mcap", LOWSTATE, _hg_definition(body), messages)
    result = convert_log(log, "g1-stock", tmp_path / "ds")
    ds = load_dataset(result.path)
    t = ds.t
    np.testing.assert_array_equal(ds.joint_array("q")[:, 3], np.float32(0.03 + t))
    warning = next(w for w in result.warnings if "definition of unitree_hg/msg/MotorState" in w)
    assert "no 'sensor'" in warning and "an extra 'lost' (uint32)" in warning, warning


# ------------------------------------------------------------------ the tick clock
def tick_map(tmp_path: Path, period: float | None = None) -> Path:
    extra = "" if period is None else f"\nstamp_counter_period = {period}"
    path = tmp_path / "tick.toml"
    path.write_text("".join(f'[{s}]\ntopic = "/lowstate"\nstamp_counter = "tick"{extra}\n'
                            for s in ("joints", "imu")))
    return path


def test_tick_stamps_remove_the_receive_jitter(tmp_path):
    rng = np.random.default_rng(3)
    jitter = rng.exponential(300_000, N).astype(np.int64)  # transport delay, 0.3 ms mean
    log = write_log(tmp_path / "j.mcap", [lowstate(k) for k in range(N)], jitter_ns=jitter)
    result = convert_log(log, "g1-stock", tmp_path / "ds", topic_map=tick_map(tmp_path))
    stamps = load_dataset(result.path).signals["stamp_ns"].to_numpy()
    steps = np.diff(stamps)
    assert steps.max() - steps.min() <= 2  # ns: the receive jitter is gone
    assert abs(steps.mean() / PERIOD_NS - 1) < 5e-4  # the fitted period, from 300 messages
    assert np.diff(T0 + np.arange(N) * PERIOD_NS + jitter).std() > 3e5  # what it was [ns]
    assert result.meta["streams"]["joints"]["stamp_source"] == "tick (fitted counter)"
    configs = Path(__file__).parents[2] / "virtualskin/models/configs"
    text = (configs / "g1-stock.toml").read_text()
    receive = tmp_path / "g1-receive.toml"  # the config's time = "receive": the log's time
    receive.write_text(text.replace('time = "tick"', 'time = "receive"').replace(
        'name = "g1-stock"', 'name = "g1-receive"', 1))
    received = convert_log(log, str(receive), tmp_path / "ds2").meta
    assert received["streams"]["joints"]["stamp_source"] == "log_time"


def test_a_counter_that_wraps_and_jumps_back_is_handled_and_counted(tmp_path):
    ticks = [(2**32 - 100 + 2 * k) % 2**32 for k in range(N)]  # wraps at k = 50
    ticks[200:] = [3 + 2 * j for j in range(N - 200)]  # a controller restart: jumps back
    log = write_log(tmp_path / "w.mcap", [lowstate(k, tick=ticks[k]) for k in range(N)])
    result = convert_log(log, "g1-stock", tmp_path / "ds", topic_map=tick_map(tmp_path))
    stamps = load_dataset(result.path).signals["stamp_ns"].to_numpy()
    assert len(stamps) == N
    assert np.abs(np.diff(stamps) - PERIOD_NS).max() <= 1
    warning = next(w for w in result.warnings if "'tick' counter has" in w)
    assert "1 wrap(s) of the uint32 counter, 1 jump(s) back" in warning, warning


@pytest.mark.parametrize("tick_jump, receive_step_ns", [
    (10**6, 0),  # a counter reset that lands 10^6 ticks above the previous value
    (0, 10 * 10**9),  # a step of the receive clock by 10 s, the counter going on
])
def test_a_forward_jump_opens_a_segment_and_is_counted(tmp_path, tick_jump, receive_step_ns):
    """A jump whose counter step disagrees with the receive step by more than the bound is a
    new segment: the stamps on both sides stay within the receive jitter."""
    rng = np.random.default_rng(5)
    delay = rng.exponential(300_000, N).astype(np.int64)  # transport delay, 0.3 ms mean
    jitter = delay + np.where(np.arange(N) >= 200, receive_step_ns, 0)
    ticks = [1000 + 2 * k + (tick_jump if k >= 200 else 0) for k in range(N)]
    log = write_log(tmp_path / "f.mcap", [lowstate(k, tick=ticks[k]) for k in range(N)],
                    jitter_ns=jitter)
    result = convert_log(log, "g1-stock", tmp_path / "ds", topic_map=tick_map(tmp_path))
    stamps = load_dataset(result.path).signals["stamp_ns"].to_numpy()
    receive = T0 + np.arange(N) * PERIOD_NS + jitter
    assert len(stamps) == N
    for side in (slice(0, 200), slice(200, N)):
        error = stamps[side] - receive[side]
        assert np.abs(error).max() <= np.ptp(delay) + 10_000, error  # [ns]
        assert np.ptp(np.diff(stamps[side])) <= 2  # the jitter removed on each side
    warning = next(w for w in result.warnings if "'tick' counter has" in w)
    assert "1 jump(s) forward" in warning and "2 segment(s)" in warning, warning
    inspect = CliRunner().invoke(main, ["inspect", str(log)])
    line = next(x for x in inspect.output.splitlines() if x.startswith("clock:"))
    assert "0 jumps back, 1 jumps forward" in line, line


def test_a_tick_period_off_by_more_than_one_percent_is_a_warning(tmp_path):
    log = write_log(tmp_path / "p.mcap", [lowstate(k) for k in range(N)])
    result = convert_log(log, "g1-stock", tmp_path / "ds",
                         topic_map=tick_map(tmp_path, period=0.00095))
    warning = next(w for w in result.warnings if "fitted period" in w)
    assert "1.0000 ms, +5.3 % off the expected 0.95 ms" in warning, warning


def test_inspect_shows_the_jitter_of_both_clocks(tmp_path):
    rng = np.random.default_rng(4)
    jitter = rng.exponential(300_000, N).astype(np.int64)
    log = write_log(tmp_path / "i.mcap", [lowstate(k) for k in range(N)], jitter_ns=jitter)
    result = CliRunner().invoke(main, ["inspect", str(log)])
    assert result.exit_code == 0, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("clock:"))
    receive = float(line.split("receive-time jitter ")[1].split(" ms")[0])
    tick = float(line.split("tick-fit jitter ")[1].split(" ms")[0])
    assert receive > 0.2 and tick < 0.001, line  # exponential 0.3 ms delays: intervals vary
    assert "tick period 1.000" in line and "0 wraps, 0 jumps back" in line, line


def test_an_mcap_whose_schema_has_no_definition_decodes_with_the_shipped_one(tmp_path):
    from mcap.writer import Writer

    store = reference_typestore("cdr")
    path = tmp_path / "noschema.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start("ros2", "test")
        schema = writer.register_schema(LOWSTATE, "ros2msg", b"")
        channel = writer.register_channel("/lowstate", "cdr", schema)
        for k in range(20):
            data = store.serialize_cdr(dict_to_message(store, LOWSTATE, lowstate(k)), LOWSTATE)
            writer.add_message(channel, T0 + k * PERIOD_NS, bytes(data), T0 + k * PERIOD_NS)
        writer.finish()
    ds = load_dataset(convert_log(path, "g1-stock", tmp_path / "ds").path)
    np.testing.assert_array_equal(ds.joint_array("q")[:, 7], np.float32(0.07 + ds.t))
