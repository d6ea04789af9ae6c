"""The ``vskin`` command line: a lazy click group that turns virtualskin errors into one line."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from typing import Any

import click

from virtualskin import __version__
from virtualskin.errors import VirtualSkinError

# command name -> "module:attribute"; modules are imported only when their command runs,
# so that `vskin --help` starts fast (no MuJoCo, cvxpy or matplotlib on the import path).
COMMANDS: dict[str, str] = {
    "robots": "virtualskin.cli.robots:robots_cmd",
    "robot": "virtualskin.cli.robots:robot_group",
    "simulate": "virtualskin.cli.simulate:simulate_cmd",
    "inspect": "virtualskin.cli.logs:inspect_cmd",
    "convert": "virtualskin.cli.logs:convert_cmd",
    "estimate": "virtualskin.cli.estimate:estimate_cmd",
    "evaluate": "virtualskin.cli.estimate:evaluate_cmd",
    "cache": "virtualskin.cli.estimate:cache_group",
    "bench": "virtualskin.cli.bench:bench_cmd",
    "report": "virtualskin.cli.report:report_cmd",
    "reproduce": "virtualskin.cli.report:reproduce_cmd",
    "identify": "virtualskin.cli.identify:identify_cmd",
    "batch": "virtualskin.cli.batch:batch_group",
    "demo": "virtualskin.cli.demo:demo_cmd",
}


def _available(name: str) -> bool:
    module = COMMANDS[name].split(":")[0]
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


class LazyGroup(click.Group):
    """A click group whose sub-commands live in their own modules, imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(name for name in COMMANDS if _available(name))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS or not _available(cmd_name):
            return None
        module_name, attribute = COMMANDS[cmd_name].split(":")
        command = getattr(importlib.import_module(module_name), attribute)
        if not isinstance(command, click.Command):
            raise TypeError(f"{COMMANDS[cmd_name]} is not a click command")
        return command

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except VirtualSkinError as err:
            click.echo(f"error: {err}", err=True)
            ctx.exit(1)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="vskin")
def main() -> None:
    """virtualskin: external forces on a floating-base robot, from its logs alone."""


def run() -> None:  # pragma: no cover - console entry used by python -m
    main(sys.argv[1:])
