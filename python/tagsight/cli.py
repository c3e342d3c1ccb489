"""The `tagsight` command line: `tagsight {detect,synth,ar,plot,demo} ...`.

Each subcommand lives in the module of its stage and registers itself here through a
``register_cli(subparsers)`` function that adds its parser and sets ``func`` to a callable taking the
parsed arguments and returning the exit code.

Errors: a bad input is reported as one line on stderr (``tagsight: error: ...``) and a non-zero exit code,
never a traceback. The exit codes, the same in every command:

====  =================================================================================================
0     success (a truncated input video is a warning: its decodable frames are processed)
1     an output could not be written (disk full, file too large, I/O error), or an internal error; what
      was written before stays consistent (the video and the poses file end at the same frame)
2     bad usage or bad input: an option out of range, an unreadable, missing or refused input file, a bad
      camera spec, an output that would overwrite an input; with several inputs (``detect``), the others
      are still processed
130   interrupted by SIGINT (Ctrl-C), 143 by SIGTERM: the current frame is finished, every output is
      closed consistently (and the plot drawn), and one line says what was saved. A second signal stops
      at once.
====  =================================================================================================
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import signal
import sys

# Modules that provide a subcommand, in the order they appear in --help.
_SUBCOMMAND_MODULES = ["detect", "synth", "ar", "plot", "demo", "marker", "batch"]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_SIGINT = 128 + int(signal.SIGINT)  # 130
EXIT_SIGTERM = 128 + int(signal.SIGTERM)  # 143


EXIT_CODES_HELP = ("Exit codes: 0 success, 1 an output could not be written, 2 bad usage or input (an unreadable "
                   "or refused input, an output that would overwrite an input), 130 interrupted (SIGINT), "
                   "143 terminated (SIGTERM): the current frame is finished and every output closed.")
"""The exit-code table in one line, the epilog of every command's --help."""


class CliError(Exception):
    """An error to report to the user as one line, with exit code 2 (bad usage / bad input) unless given."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived where the run could not stop at a frame boundary (``signum`` says which)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def error(message: str) -> None:
    """Prints one error line to stderr (the run goes on)."""
    print(f"tagsight: error: {_one_line(message)}", file=sys.stderr)


def warn(message: str) -> None:
    print(f"tagsight: warning: {_one_line(message)}", file=sys.stderr)


def _one_line(message) -> str:
    if isinstance(message, BaseException):
        from .files import describe_error

        return describe_error(message)
    s = str(message).strip()
    return s.splitlines()[0] if s else "unknown error"


def exit_code_for(signum: int) -> int:
    """The exit code of a run stopped by ``signum`` (128 + its number: 130 SIGINT, 143 SIGTERM)."""
    return 128 + int(signum)


# ---------------------------------------------------------------------------------------------------
# Signals: SIGTERM is handled like SIGINT; inside a `graceful()` block the first one only asks to stop.
# ---------------------------------------------------------------------------------------------------

_state = {"graceful": 0, "signum": None}


def _on_signal(signum, frame):
    if _state["graceful"] and _state["signum"] is None:
        _state["signum"] = int(signum)  # the run loop stops after the current frame
        return
    raise Interrupted(signum)


def stop_requested() -> int | None:
    """The signal number that asked the current run to stop (SIGINT or SIGTERM), or None."""
    return _state["signum"]


@contextlib.contextmanager
def graceful():
    """Within this block the first SIGINT/SIGTERM only sets :func:`stop_requested` (the command polls it
    between frames and finishes cleanly); a second one raises :class:`Interrupted`. Outside, a signal
    raises :class:`Interrupted` at once."""
    _state["graceful"] += 1
    try:
        yield stop_requested
    finally:
        _state["graceful"] -= 1


@contextlib.contextmanager
def _signal_handlers():
    old = {}
    _state["signum"] = None
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                old[s] = signal.signal(s, _on_signal)
            except (ValueError, OSError):  # not the main thread: leave signals alone
                pass
        yield
    finally:
        for s, h in old.items():
            with contextlib.suppress(ValueError, OSError):
                signal.signal(s, h)


# ---------------------------------------------------------------------------------------------------
# Argument types (numbers checked at parse time) and the parser
# ---------------------------------------------------------------------------------------------------

def number(lo: float | None = None, hi: float | None = None, *, integer: bool = False, lo_open: bool = False):
    """An argparse ``type``: a finite number (``integer``: an integer) in [lo, hi] (``lo_open``: (lo, hi])."""

    def parse(text: str):
        kind = "an integer" if integer else "a number"
        try:
            v = int(text, 10) if integer else float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        bad_lo = lo is not None and (v <= lo if lo_open else v < lo)
        bad_hi = hi is not None and v > hi
        if bad_lo or bad_hi:
            left = "(" if lo_open else "["
            rng = f"{left}{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}]"
            raise argparse.ArgumentTypeError(f"must be {kind} in {rng}, got {text}")
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (``tagsight: error: <command>: ...``) and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse's API
        prog = self.prog.replace("tagsight", "", 1).strip()
        where = f"{prog}: " if prog else ""
        print(f"tagsight: error: {where}{_one_line(message)} (see tagsight {prog + ' ' if prog else ''}--help)",
              file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def add_camera_options(p: argparse.ArgumentParser, without: str) -> None:
    """The --camera and --tag-size options shared by the subcommands; `without` says what happens when
    --camera is not given."""
    p.add_argument("--camera", metavar="fx,fy,cx,cy|FILE.json",
                   help='intrinsics: "fx,fy,cx,cy" or a camera file (JSON {"K": 3x3, "dist": [k1,k2,p1,p2,k3]}, '
                        f"dist optional, or OpenCV calibration YAML); {without}")
    p.add_argument("--tag-size", type=number(0, 1e9, lo_open=True), default=1.0, metavar="S",
                   help="side of the tag's black square, the unit of t in the poses (default 1)")


def camera_option(spec: str | None):
    """``--camera`` → (K, dist), the one parser every command uses (a spec "fx,fy,cx,cy" or a camera file,
    see :func:`tagsight.geometry.parse_camera`). Raises :class:`CliError` with one line naming the option
    and the spec once."""
    if spec is None:
        return None, None
    import numpy as np

    from .geometry import parse_camera

    try:
        K, dist = parse_camera(spec)
    except (ValueError, OSError) as e:
        # The parsers' messages start with what they read ('camera "1,2,3": ...', "camera file 'c.json': ...");
        # the option's name goes in front of that, the spec is not repeated.
        msg = _one_line(e)
        raise CliError("--" + msg if msg.startswith("camera ") else f"--camera {spec!r}: {msg}") from None
    return np.asarray(K, dtype=float), (None if dist is None else [float(v) for v in np.ravel(dist)])


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="tagsight",
        description="Planar-marker augmented reality: detect course AR tags, estimate pose, draw on video.",
        epilog=EXIT_CODES_HELP,
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"tagsight {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMAND_MODULES:
        try:
            mod = importlib.import_module(f"tagsight.{name}")
        except ImportError:
            continue
        reg = getattr(mod, "register_cli", None)
        if reg is not None:
            reg(sub)
    return parser


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    print(f"tagsight: warning: {str(message).splitlines()[0] if str(message) else category.__name__}", file=sys.stderr)


def _quiet_stdout() -> None:
    # The reader went away (e.g. `| head`): keep Python's exit-time flush quiet too.
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    import warnings

    from .files import WriteError

    warnings.showwarning = _one_line_warning
    with _signal_handlers():
        try:
            parser = build_parser()
            args = parser.parse_args(argv)
            if not getattr(args, "func", None):
                parser.print_help(sys.stderr)
                return EXIT_USAGE
            return int(args.func(args) or 0)
        except SystemExit as e:
            return e.code if isinstance(e.code, int) else EXIT_USAGE
        except CliError as e:
            error(str(e))
            return e.code
        except Interrupted as e:
            error(f"interrupted ({signal.Signals(e.signum).name})")
            return exit_code_for(e.signum)
        except KeyboardInterrupt:
            error("interrupted (SIGINT)")
            return EXIT_SIGINT
        except BrokenPipeError:
            _quiet_stdout()
            return EXIT_OK
        except WriteError as e:
            error(e)
            return EXIT_FAILURE
        except (ValueError, TypeError, OSError) as e:
            error(e)
            return EXIT_USAGE
        except RecursionError:
            error("input nested too deeply to read")
            return EXIT_USAGE
        except MemoryError:
            error("out of memory")
            return EXIT_FAILURE
        except Exception as e:  # noqa: BLE001 - a bug: one line, the traceback on request
            if os.environ.get("TAGSIGHT_DEBUG"):
                raise
            error(f"internal error: {e.__class__.__name__}: {_one_line(e)} (run with TAGSIGHT_DEBUG=1 for the "
                  "traceback, and please report it)")
            return EXIT_FAILURE
