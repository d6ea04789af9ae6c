"""The ``vskin`` command line: a lazy click group whose one error handler prints one line."""

from __future__ import annotations

import importlib
import importlib.util
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any, NoReturn

import click
from click.exceptions import NoArgsIsHelpError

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
    "export": "virtualskin.cli.export:export_cmd",
    "reproduce": "virtualskin.cli.report:reproduce_cmd",
    "identify": "virtualskin.cli.identify:identify_cmd",
    "batch": "virtualskin.cli.batch:batch_group",
    "demo": "virtualskin.cli.demo:demo_cmd",
}

EXIT_BAD_INPUT = 1
"""Exit status of every bad input: virtualskin errors and command-line usage errors alike."""

EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT, the shell's convention)."""

EXIT_TERMINATED = 143
"""Exit status after SIGTERM (128 + SIGTERM: ``timeout``, Slurm, a batch stopping a job)."""


class Terminated(SystemExit):
    """SIGTERM arrived: raised where the command is, so that every cleanup on the way out
    (``except BaseException``, ``atomic_write``, ``LogWriter.abort``) removes its
    temporaries; not an ``Exception``, so nothing converts it to an error."""


def _terminate(signum: int, frame: Any) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup
    raise Terminated(EXIT_TERMINATED)


def _available(name: str) -> bool:
    module = COMMANDS[name].split(":")[0]
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def one_line(message: str) -> str:
    """``message`` with its line breaks and runs of blanks folded into single spaces."""
    return " ".join(message.split())


def usage_line(err: click.ClickException) -> str:
    """A click error as one line: its message, and for a usage error the help to read."""
    line = one_line(err.format_message()).removesuffix(".")
    if line[:2].istitle():  # click's "No such option" reads like the library's messages
        line = line[0].lower() + line[1:]
    ctx = getattr(err, "ctx", None)
    if isinstance(err, click.UsageError) and ctx is not None:
        line += f" (see '{ctx.command_path} {max(ctx.help_option_names, key=len)}')"
    return line


def os_error_line(err: OSError) -> str:
    """An ``OSError`` as one line: the path(s) it names and the system's reason."""
    paths = [str(p) for p in (err.filename, err.filename2) if p is not None]
    reason = err.strerror or str(err) or type(err).__name__
    return ": ".join([*paths, reason])


def _fail(message: str, status: int) -> NoReturn:
    click.echo(f"error: {message}", err=True)
    sys.exit(status)


class LazyGroup(click.Group):
    """A click group whose sub-commands live in their own modules, imported on first use.

    Its ``main`` is the command line's one error handler: a ``VirtualSkinError``, a click
    usage error or bad parameter, an ``OSError`` (a file that cannot be read or written: no
    such file, disk full, read-only file system, permission denied) and Ctrl-C each end as
    one ``error: ...`` line on stderr, with exit status 1 (130 for Ctrl-C). SIGTERM raises
    ``Terminated`` where the command is, so that its cleanups run, and ends as ``error:
    terminated`` with status 143. Any other exception is a bug and keeps its traceback.
    """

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
        except KeyboardInterrupt:  # caught here: click's main would print "Aborted!" first
            click.echo("error: interrupted", err=True)
            ctx.exit(EXIT_INTERRUPTED)

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **extra)
        on_main_thread = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, _terminate) if on_main_thread else None
        try:
            status = super().main(args, prog_name, complete_var, False, **extra)
        except Terminated:
            _fail("terminated", EXIT_TERMINATED)
        except VirtualSkinError as err:
            _fail(one_line(str(err)), EXIT_BAD_INPUT)
        except NoArgsIsHelpError as err:  # a bare group (`vskin`, `vskin cache`): its help
            err.show()
            sys.exit(EXIT_BAD_INPUT)
        except click.ClickException as err:
            _fail(usage_line(err), EXIT_BAD_INPUT)
        except click.Abort:
            _fail("aborted", EXIT_BAD_INPUT)
        except OSError as err:  # what the library did not already convert at its boundary
            _fail(one_line(os_error_line(err)), EXIT_BAD_INPUT)
        finally:
            if on_main_thread:  # None: a handler not set from Python, i.e. the default
                signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)
        # click returns the status of ctx.exit(status), or the command's own return value
        sys.exit(status if isinstance(status, int) else 0)


@click.group("vskin", cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="vskin")
def main() -> None:
    """virtualskin: external forces on a floating-base robot, from its logs alone."""
