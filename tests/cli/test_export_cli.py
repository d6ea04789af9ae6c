"""``vskin export``: the log copied byte for byte (--with-log), overwrite rules, one error line
per bad input, and the export command the reports print."""

from __future__ import annotations

import hashlib
import json
import shlex
import shutil
from pathlib import Path

import pytest

from tests.cli_helpers import one_error_line, run_cli
from tests.reports.synthetic import write_synthetic_dataset
from virtualskin.data.convert import sha256_of
from virtualskin.data.logs import open_log
from virtualskin.pipeline.experiments.synthetic_log import write_synthetic_log
from virtualskin.reports.campaign import Campaign, export_lines
from virtualskin.reports.report import export_command


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _with_source(dataset: Path, log: Path) -> Path:
    """``dataset`` with ``meta.json``'s ``source`` naming ``log`` as ``convert`` records it."""
    meta_path = dataset / "meta.json"
    meta = json.loads(meta_path.read_text())
    with open_log(log) as reader:
        fmt = reader.format
    meta["source"] = {"path": str(log.resolve()), "format": fmt, "sha256": sha256_of(log)}
    meta_path.write_text(json.dumps(meta))
    return dataset


@pytest.fixture(scope="module")
def made(g1, tmp_path_factory):
    """A small dataset with one estimate (report fixtures' synthetic one: 2 s, 50 Hz) and two
    short logs (MCAP CDR, ROS 1 bag) it may name as its source."""
    folder = tmp_path_factory.mktemp("export")
    dataset = write_synthetic_dataset(folder / "ds", g1, pulls=1, duration=2.0)
    logs = {name: write_synthetic_log(folder / name, g1.joint_names, seconds=0.3,
                                      rate_hz=200.0, truth=False)
            for name in ("log.mcap", "log.bag")}
    return dataset, logs


@pytest.fixture()
def dataset(made, tmp_path):
    source, logs = made
    copy = shutil.copytree(source, tmp_path / "ds")
    return _with_source(copy, logs["log.mcap"])


def _copied(export: Path) -> list[tuple[str, int, int, bytes, str, str, bytes]]:
    """The messages of ``export`` not under /vskin/, read with the mcap library."""
    from mcap.reader import make_reader

    with export.open("rb") as stream:
        return [(channel.topic, message.log_time, message.publish_time, message.data,
                 channel.message_encoding, schema.encoding if schema else "",
                 schema.data if schema else b"")
                for schema, channel, message in make_reader(stream).iter_messages()
                if not channel.topic.startswith("/vskin/")]


def _check_copy(export: Path, log: Path) -> int:
    """That ``export`` holds every message of ``log`` byte for byte, with its times, encoding
    and schema text, in log-time order; returns how many."""
    copied = _copied(export)
    with open_log(log) as reader:  # the project's own reader, independent of rosbags/mcap
        original = sorted((m.topic, m.log_time_ns, bytes(m.data)) for m in reader.messages())
        topics = reader.topics
    assert sorted((topic, t, data) for topic, t, _, data, *_ in copied) == original
    assert [t for _, t, *_ in copied] == sorted(t for _, t, *_ in copied)
    for topic, log_time, publish_time, _, encoding, schema_encoding, schema_data in copied:
        info = topics[topic]
        assert publish_time == log_time  # the writer publishes at log time; bags record none
        assert encoding == info.encoding == ("ros1" if log.suffix == ".bag" else "cdr")
        assert schema_encoding == ("ros1msg" if encoding == "ros1" else "ros2msg")
        assert schema_data.decode() == info.definition[1]
    return len(original)


def test_with_log_copies_a_ros1_bag_byte_for_byte(made, tmp_path):
    source, logs = made
    log = logs["log.bag"]
    dataset = _with_source(shutil.copytree(source, tmp_path / "ds"), log)
    out = tmp_path / "view.mcap"
    result = run_cli("export", dataset, "-o", out, "--with-log")
    assert result.exit_code == 0, result.output + result.stderr
    count = _check_copy(out, log)
    assert f"{count} messages of {log.resolve()}" in result.output
    assert not [p.name for p in tmp_path.iterdir() if ".vskin-" in p.name]


def test_overwrite_replaces_an_export_never_a_foreign_file(dataset, made, tmp_path):
    out = tmp_path / "view.mcap"
    plain = run_cli("export", dataset, "-o", out)
    assert plain.exit_code == 0, plain.stderr
    assert _copied(out) == []  # without --with-log: the export's own topics only
    layout = out.with_suffix(".layout.json")
    first = _sha(out)
    line = one_error_line(run_cli("export", dataset, "-o", out, "--with-log"))
    assert "exists already" in line and "--overwrite" in line
    assert _sha(out) == first
    again = run_cli("export", dataset, "-o", out, "--with-log", "--overwrite")
    assert again.exit_code == 0, again.stderr
    count = _check_copy(out, made[1]["log.mcap"])  # now with the log inside, byte for byte
    assert f"{count} messages of" in again.output
    assert not [p.name for p in tmp_path.iterdir() if ".vskin-" in p.name]
    for foreign in (out, layout):
        keep = foreign.read_bytes()
        foreign.write_bytes(b"someone else's file")
        line = one_error_line(run_cli("export", dataset, "-o", out, "--overwrite"))
        assert "not a" in line and "refusing to replace it" in line and str(foreign) in line
        assert foreign.read_bytes() == b"someone else's file"
        foreign.write_bytes(keep)


def test_bad_inputs_say_one_line_and_replace_nothing(dataset, made, tmp_path):
    log = made[1]["log.mcap"]
    out = tmp_path / "view.mcap"
    watched = [log, dataset / "meta.json", dataset / "signals.parquet",
               dataset / "estimates-dynamic.parquet"]
    before = {p: _sha(p) for p in watched}
    folder = tmp_path / "folder.mcap"
    folder.mkdir()
    cases = {
        "does not exist": ["export", tmp_path / "nowhere", "-o", out],
        "estimates: dynamic": ["export", dataset, "-o", out, "--variant", "nosuch"],
        "inside or over the input": ["export", dataset, "-o", dataset / "view.mcap"],
        "written onto": ["export", dataset, "-o", log, "--with-log", "--overwrite"],
        ".mcap": ["export", dataset, "-o", tmp_path / "view.txt"],
        "refusing to replace": ["export", dataset, "-o", folder, "--overwrite"],
        "--rate": ["export", dataset, "-o", out, "--rate", "0"],
    }
    for expected, args in cases.items():
        line = one_error_line(run_cli(*args))
        assert expected in line, (args, line)
    bare = shutil.copytree(dataset, tmp_path / "bare")
    for table in bare.glob("estimates-*"):
        table.unlink()
    line = one_error_line(run_cli("export", bare, "-o", out))
    assert "vskin estimate" in line
    assert not out.exists() and not out.with_suffix(".layout.json").exists()
    assert {p: _sha(p) for p in watched} == before


def test_with_log_refuses_a_moved_or_changed_log(made, tmp_path):
    source, logs = made
    log = shutil.copy(logs["log.mcap"], tmp_path / "moved.mcap")
    dataset = _with_source(shutil.copytree(source, tmp_path / "ds"), Path(log))
    out = tmp_path / "view.mcap"
    Path(log).write_bytes(Path(log).read_bytes()[:-1] + b"\0")
    line = one_error_line(run_cli("export", dataset, "-o", out, "--with-log"))
    assert "has changed since it was converted" in line and str(Path(log).resolve()) in line
    Path(log).unlink()
    line = one_error_line(run_cli("export", dataset, "-o", out, "--with-log"))
    assert "does not exist any more" in line and str(Path(log).resolve()) in line
    assert not out.exists() and not out.with_suffix(".layout.json").exists()


def test_the_printed_command_runs(dataset, tmp_path):
    spaced = dataset.rename(tmp_path / "my data")
    command = export_command(spaced)
    args = shlex.split(command)
    assert args[:2] == ["vskin", "export"]
    result = run_cli(*args[1:])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "my data-view.mcap").is_file()
    assert (tmp_path / "my data-view.layout.json").is_file()


def test_campaign_lists_the_export_of_each_ok_log(tmp_path):
    import pandas as pd

    summary = pd.DataFrame({"path": ["/a.mcap", "/b.mcap", "/c.mcap"],
                            "dataset": ["a", "b", "c"], "status": ["ok", "failed", "ok"]})
    campaign = Campaign(tmp_path, summary, pd.DataFrame(), ("dynamic",))
    assert export_lines(campaign) == [f"#1  {export_command(tmp_path / 'a')}",
                                      f"#3  {export_command(tmp_path / 'c')}"]
    assert export_lines(Campaign(tmp_path, summary, pd.DataFrame(), ())) == []
