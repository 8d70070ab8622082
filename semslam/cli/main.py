"""Entry point of the ``semslam`` command.

Each command is a module in :mod:`semslam.cli.commands` exposing ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``; add it to ``COMMANDS`` below.
Expected errors (:class:`SemslamError`) print one line on stderr and exit with the
error's status (1 bad data, 2 bad usage); a traceback is a bug.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import signal
import sys
from collections.abc import Iterator, Sequence
from types import ModuleType
from typing import Any

from semslam import __version__
from semslam.core.errors import SemslamError

#: command modules, in the order ``--help`` lists them
COMMANDS: tuple[str, ...] = (
    "simulate",
    "run_cmd",
    "eval_cmd",
    "query_cmd",
    "plot_cmd",
    "export_cmd",
    "merge_cmd",
    "localize_cmd",
    "config_cmd",
)


def _load_commands() -> list[ModuleType]:
    return [importlib.import_module(f"semslam.cli.commands.{name}") for name in COMMANDS]


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line plus a hint, exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="semslam",
        description="Semantic 2D SLAM: build labelled maps from lidar, odometry and cameras, "
        "share them between ground and aerial robots, and query them.",
        epilog="Run 'semslam COMMAND --help' for the options of one command.",
    )
    parser.add_argument("--version", action="version", version=f"semslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for module in _load_commands():
        p = sub.add_parser(
            module.NAME,
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", module.HELP),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        p.add_argument(
            "--config",
            metavar="FILE",
            help="TOML file overriding the default configuration (see 'semslam config --dump')",
        )
        p.add_argument(
            "-v", "--verbose", action="count", default=0, help="more log output (repeatable)"
        )
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summaries")
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that every atomic write cleans up."""


#: signals received while a command ran. A signal that lands while a C extension
#: initialises (GTSAM's import) comes back wrapped as an ImportError, so the
#: error handling below asks this list rather than the exception's type.
_RECEIVED: list[int] = []


def _on_signal(signum: int, frame: object) -> None:
    _RECEIVED.append(signum)
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


@contextlib.contextmanager
def _signals_raise() -> Iterator[None]:
    """SIGINT and SIGTERM raise in the main thread for the command's duration."""
    _RECEIVED.clear()
    previous: dict[signal.Signals, Any] = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, _on_signal)
        except ValueError:  # not the main thread (e.g. called from a test runner thread)
            pass
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _interrupted(command: str, terminated: bool) -> int:
    what = "terminated" if terminated else "interrupted"
    print(f"semslam {command}: {what}; nothing half-written was left", file=sys.stderr)
    return 143 if terminated else 130


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # before a command started (parsing, imports)
        print("semslam: interrupted", file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(
        level=level, format="semslam: %(levelname)s: %(message)s", stream=sys.stderr
    )
    try:
        with _signals_raise():
            return int(args._run(args))
    except KeyboardInterrupt as err:
        return _interrupted(args.command, isinstance(err, Terminated))
    except (SemslamError, OSError) as err:
        if _RECEIVED:  # a signal that surfaced as another error (see _RECEIVED)
            return _interrupted(args.command, _RECEIVED[0] == signal.SIGTERM)
        return _report(args.command, err)
    except Exception:
        if _RECEIVED:
            return _interrupted(args.command, _RECEIVED[0] == signal.SIGTERM)
        raise  # a bug: keep its traceback


def _report(command: str, err: SemslamError | OSError) -> int:
    """The one line an expected error prints, and its exit status."""
    if isinstance(err, BrokenPipeError):  # output piped into e.g. `head`
        return 1
    if isinstance(err, SemslamError):
        # one line, whatever a wrapped library put into the message
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"semslam {command}: error: {message}", file=sys.stderr)
        return err.exit_status
    # a file that cannot be read or written (permissions, full disk, a folder in the way)
    where = f" {err.filename}" if getattr(err, "filename", None) else ""
    print(
        f"semslam {command}: error: cannot read or write{where}: {err.strerror or err}",
        file=sys.stderr,
    )
    return 1
