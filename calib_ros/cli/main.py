"""``calib-ros <verb>``: argparse subcommands, each a module with ``add_arguments`` and ``run``.

Verbs are imported lazily so that ``calib-ros info`` does not pay for OpenCV or
rclpy. ``main`` is the only place that turns a :class:`CalibError` into an exit
code and a one-line ``error: ...`` on stderr: a user never sees a traceback for
bad input.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import os
import re
import sys
from collections.abc import Sequence
from typing import NoReturn

from calib_ros import __version__
from calib_ros.core.errors import CalibError

#: verb -> (module, one-line help). Each module defines add_arguments(parser) and run(args) -> int.
VERBS: dict[str, tuple[str, str]] = {
    "info": ("calib_ros.cli.info", "show what a bag holds (topics, sizes, ground truth)"),
    "synth": ("calib_ros.cli.synth", "render synthetic stereo bags with ground truth"),
    "calibrate": ("calib_ros.cli.calibrate", "calibrate a camera or a stereo rig"),
    "calibrate-points": ("calib_ros.cli.calibrate_points",
                         "calibrate one camera from 3-D/2-D correspondences (CSV)"),
    "track": ("calib_ros.cli.track", "track rigid bodies in a stereo bag"),
}


#: Library errors name the keyword argument (or node parameter) to change, in backticks;
#: on the command line the message names the flag instead (one table for every verb).
FLAGS: dict[str, str] = {
    "board": "--board/--cols/--rows/--square",
    "calibration": "--calibration",
    "compare_truth": "--compare-truth",
    "fix_skew": "--fix-skew",
    "frames": "--frames",
    "left_topic": "--left-topic",
    "method": "--method",
    "out": "--out",
    "overwrite": "--force",
    "report": "--report",
    "right_topic": "--right-topic",
    "save_session": "--save-session",
    "slop": "--slop-ms",
    "swap": "--swap",
}


def cli_message(message: str) -> str:
    """A library error message as the command line says it: `name` becomes its flag."""
    return re.sub(r"`([a-z_]+)`", lambda m: FLAGS.get(m.group(1), m.group(1)), message)


class _Parser(argparse.ArgumentParser):
    """Argparse with usage errors on one line and exit code 1 (bad input).

    The README keeps exit code 2 for a refusal by the quality gate.
    """

    def error(self, message: str) -> NoReturn:
        hint = ""
        if "unrecognized arguments" in message:
            hint = ("; a glob such as --images 'left/*.png' must be quoted, or the shell "
                    "expands it into many arguments")
        self.exit(1, f"error: {message}{hint} (see {self.prog} --help)\n")


def _non_finite_option(args: argparse.Namespace) -> str | None:
    """The first float option given as nan or inf (argparse's float() accepts them)."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            return f"--{name.replace('_', '-')} {value} is not a finite number; give a number"
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only`` a verb name, only that verb's module is imported."""
    parser = _Parser(
        prog="calib-ros",
        description="Stereo camera calibration and rigid-body tracking for ROS 2 labs.",
    )
    parser.add_argument("--version", action="version", version=f"calib_ros {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output on stderr (-vv for debug)")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module_name, help_text) in VERBS.items():
        if only is not None and verb != only:
            sub.add_parser(verb, help=help_text, add_help=False)
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(verb, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The ``calib-ros`` command: parse ``argv``, run the verb, map errors to exit codes.

    Args:
        argv: the arguments after the program name (default ``sys.argv[1:]``).

    Returns:
        The exit code: 0 success, 1 bad input, 2 refused by the quality gate, 130
        interrupted.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    # Import only the verb that runs (start-up time matters for offline calibration).
    verb = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(verb if verb in VERBS else "")  # "": no verb module (--help)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2) if args.verbose else logging.INFO,
        format="%(message)s",
        stream=sys.stderr,
    )
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 1
    bad = _non_finite_option(args)
    if bad is not None:
        print(f"error: {bad}", file=sys.stderr)
        return 1
    try:
        return int(args._run(args))
    except CalibError as err:
        print(f"error: {cli_message(str(err))}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `calib-ros info BAG | head`
        sys.stderr.close()
        return 0


def entry() -> None:
    """The ``calib-ros`` console script: :func:`main`, then exit without the teardown.

    Finalizing the interpreter (freeing the state of scipy, OpenCV and numpy) takes tens
    of ms after the work is done, a few % of calibrating a 20 s bag. By then every file has
    been written and closed, so the streams are flushed and the process ends at once
    (``os._exit``, as mypy does). In-process callers (tests, scripts) use :func:`main`.
    """
    code = main()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more to say
            pass
    os._exit(code)


__all__ = ["FLAGS", "VERBS", "build_parser", "cli_message", "entry", "main"]
