"""The command line's one error handler: every bad input is one ``error:`` line and exit 1."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.cli_helpers import one_error_line, run_cli
from virtualskin.cli import COMMANDS
from virtualskin.errors import ModelError

NOPE = "/nonexistent/virtualskin-test"

# (command line, a fragment the one line must hold): per command a bad flag, a bad choice
# or value, a missing argument and a nonexistent path (where the command has them)
BAD_INPUT = [
    (["--frob"], "no such option '--frob'"),
    (["nosuch"], "no such command 'nosuch'"),
    (["robots", "--frob"], "'--frob'"),
    (["robots", "extra"], "unexpected extra argument"),
    (["robot", "show", "--frob"], "'--frob'"),
    (["robot", "show"], "missing argument 'ROBOT'"),
    (["robot", "show", f"{NOPE}.toml"], "does not exist"),
    (["robot", "show", "r2d2"], "built-ins:"),
    (["simulate", "push", "-o", "x.mcap", "--frob"], "'--frob'"),
    (["simulate", "push", "-o", "x.mcap", "--noise", "loud"], "'--noise'"),
    (["simulate", "push", "-o", "x.mcap", "--direction", "up"], "'--direction'"),
    (["simulate", "push", "-o", "x.mcap", "--format", "zip"], "'--format'"),
    (["simulate", "push", "-o", "x.mcap", "--rate", "-5"], "'--rate'"),
    (["simulate", "push", "-o", "x.mcap", "--rate", "nan"], "'--rate'"),
    (["simulate", "push", "-o", "x.mcap", "--mismatch", "-0.1"], "'--mismatch'"),
    (["simulate", "push", "-o", "x.mcap", "--robot", "r2d2"], "'--robot'"),
    (["simulate", "stand", "-o", "x.mcap", "--magnitude", "5"], "only apply to the push"),
    (["simulate", "push"], "missing option '-o' / '--output'"),
    (["simulate"], "missing argument 'SCENARIO'"),
    (["simulate", f"{NOPE}.toml", "-o", "x.mcap"], "does not exist"),
    (["inspect", "--frob"], "'--frob'"),
    (["inspect"], "missing argument 'LOG'"),
    (["inspect", f"{NOPE}.mcap"], "does not exist"),
    (["convert", "x.mcap", "--robot", "g1", "-o", "ds", "--frob"], "'--frob'"),
    (["convert", "x.mcap", "--robot", "g1", "-o", "ds", "--rate", "0"], "'--rate'"),
    (["convert", "x.mcap", "-o", "ds"], "missing option '--robot'"),
    (["convert"], "missing argument 'LOG'"),
    (["convert", f"{NOPE}.mcap", "--robot", "g1", "-o", "ds"], "does not exist"),
    (["estimate", "ds", "--frob"], "'--frob'"),
    (["estimate", "ds", "--variant", "kalman"], "'--variant'"),
    (["estimate", "ds", "--solver", "scipy"], "'--solver'"),
    (["estimate", "ds", "--weights", "default"], "'--weights'"),
    (["estimate", "ds", "--geometry", "sphere"], "'--geometry'"),
    (["estimate", "ds", "--contact", "poke"], "'--contact'"),
    (["estimate", "ds", "--tare", "-1"], "'--tare'"),
    (["estimate", "ds", "--tare", "0.3", "--no-tare"], "exclude each other"),
    (["estimate"], "missing argument 'DATASET'"),
    (["estimate", NOPE], "does not exist"),
    (["evaluate", "ds", "--frob"], "'--frob'"),
    (["evaluate"], "missing argument 'DATASET'"),
    (["evaluate", NOPE], "does not exist"),
    (["cache", "list", "--frob"], "'--frob'"),
    (["cache", "list"], "missing argument 'DATASET'"),
    (["cache", "list", NOPE], "does not exist"),
    (["cache", "clear", NOPE], "does not exist"),
    (["cache", "purge"], "no such command 'purge'"),
    (["bench", "--frob"], "'--frob'"),
    (["bench", "--samples", "5"], "'--samples'"),
    (["bench", "--robot", f"{NOPE}.toml"], "does not exist"),
    (["report", "ds", "--frob"], "'--frob'"),
    (["report"], "missing argument 'DATASET'"),
    (["report", NOPE], "does not exist"),
    (["export", "ds", "-o", "v.mcap", "--frob"], "'--frob'"),
    (["export", "ds"], "missing option '-o' / '--output'"),
    (["export", "ds", "-o", "v.mcap", "--rate", "0"], "'--rate'"),
    (["export", NOPE, "-o", "v.mcap"], "does not exist"),
    (["reproduce", "fig9", "-o", "out"], "'FIGURE'"),
    (["reproduce", "fig4"], "missing option '-o' / '--output'"),
    (["reproduce"], "missing argument 'FIGURE'"),
    (["identify", "ds", "-o", "p.toml", "--frob"], "'--frob'"),
    (["identify", ".", "-o", "p.toml", "--method", "svd"], "'--method'"),
    (["identify"], "missing argument 'DATASET'"),
    (["identify", NOPE, "-o", "p.toml"], "does not exist"),
    (["batch", "run", "--frob"], "'--frob'"),
    (["batch", "run", ".", "--robot", "g1", "-o", "out", "--variant", "kalman"], "'--variant'"),
    (["batch", "run", ".", "-o", "out"], "missing option '--robot'"),
    (["batch", "run", NOPE, "--robot", "g1", "-o", "out"], "does not exist"),
    (["batch", "report"], "missing argument 'OUTDIR'"),
    (["batch", "report", NOPE], "does not exist"),
    (["demo", "--frob"], "'--frob'"),
    (["demo", "--seed", "abc"], "'--seed'"),
    (["demo", "--robot", f"{NOPE}.toml"], "does not exist"),
]


@pytest.mark.parametrize("args, fragment", BAD_INPUT, ids=[" ".join(a) for a, _ in BAD_INPUT])
def test_bad_input_is_one_error_line_and_exit_1(args: list[str], fragment: str,
                                                tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    line = one_error_line(run_cli(*args))
    assert fragment in line, line
    if args[0] != "demo":  # demo makes its output folder first
        assert list(tmp_path.iterdir()) == []  # nothing written


def test_every_command_in_the_table_is_checked() -> None:
    assert {args[0] for args, _ in BAD_INPUT if args[0] in COMMANDS} == set(COMMANDS)


def test_a_usage_error_names_the_help_to_read() -> None:
    line = one_error_line(run_cli("estimate", "ds", "--frob"))
    assert line.startswith("error: no such option '--frob'")
    assert line.endswith("(see 'vskin estimate --help')")


@pytest.mark.parametrize("command", [[]] + [name.split() for name in
                                            ("robots", "robot show", "simulate", "inspect",
                                             "convert", "estimate", "evaluate", "cache list",
                                             "cache clear", "bench", "report", "export", "reproduce",
                                             "identify", "batch run", "batch report",
                                             "demo")])
def test_help_exits_0(command: list[str]) -> None:
    result = run_cli(*command, "--help")  # also reads every choice from the library's registry
    assert result.exit_code == 0, (result.output, result.exception)
    assert result.output.startswith("Usage: vskin")


def test_a_bare_group_shows_its_help_and_exits_1() -> None:
    result = run_cli("cache")
    assert result.exit_code == 1
    assert "Usage: vskin cache" in result.stderr and "list" in result.stderr


def test_a_library_error_is_folded_into_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken() -> list[str]:
        raise ModelError("first line\n  second line")

    monkeypatch.setattr("virtualskin.cli.robots.builtin_names", broken)
    assert one_error_line(run_cli("robots")) == "error: first line second line"


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupted() -> list[str]:
        raise KeyboardInterrupt

    monkeypatch.setattr("virtualskin.cli.robots.builtin_names", interrupted)
    result = run_cli("robots")
    assert result.exit_code == 130
    assert result.stderr.strip().splitlines() == ["error: interrupted"]


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    def buggy() -> list[str]:
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr("virtualskin.cli.robots.builtin_names", buggy)
    result = run_cli("robots")
    assert isinstance(result.exception, ZeroDivisionError)  # not swallowed into a line


def test_choices_and_defaults_are_the_library_s() -> None:
    from virtualskin.cli.estimate import estimate_cmd
    from virtualskin.pipeline.estimate import (
        CONTACT_CHOICES,
        GEOMETRY_CHOICES,
        SOLVER_CHOICES,
        VARIANTS,
        WEIGHT_CHOICES,
        make_params,
    )

    choices = {p.name: getattr(p.type, "choices", None) for p in estimate_cmd.params}
    assert choices["variants"] == VARIANTS
    assert choices["solver"] == SOLVER_CHOICES
    assert choices["weights"] == WEIGHT_CHOICES
    assert choices["contact"] == CONTACT_CHOICES
    assert choices["geometry"] == GEOMETRY_CHOICES
    defaults = make_params()
    help_text = " ".join(run_cli("estimate", "--help").output.split())
    for option, value in (("--solver [numpy|cvxpy]", defaults.accel.solver),
                          ("--weights", defaults.accel.weights),
                          ("--tare", defaults.wrench.tare_s),
                          ("--contact", defaults.locate.contact),
                          ("--geometry", defaults.locate.geometry)):
        after = help_text.split(option, 1)[1]
        assert after.split("--", 1)[0].rstrip().endswith(f"[default: {value}]"), (option, after)
    assert "median residual" in help_text and "mean residual" not in help_text


def test_vskin_help_does_not_import_the_library() -> None:
    code = ("import sys; from virtualskin.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('numpy', 'pandas', 'pinocchio', 'mujoco', 'matplotlib') "
            "if m in sys.modules]\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.splitlines()[-1] == "", out
