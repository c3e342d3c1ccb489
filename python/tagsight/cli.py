"""The `tagsight` command line: `tagsight {detect,synth,ar,plot,demo} ...`.

Each subcommand lives in the module of its stage and registers itself here through a
``register_cli(subparsers)`` function that adds its parser and sets ``func`` to a callable taking the
parsed arguments and returning the exit code.

Errors: a bad input is reported as one line on stderr (``tagsight: error: ...``) and a non-zero exit code,
never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that provide a subcommand, in the order they appear in --help.
_SUBCOMMAND_MODULES = ["detect", "synth", "ar", "plot", "demo", "marker"]


class CliError(Exception):
    """An error to report to the user as one line, with exit code 2 unless given."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def error(message: str) -> None:
    """Prints one error line to stderr (the run goes on)."""
    print(f"tagsight: error: {message}", file=sys.stderr)


def warn(message: str) -> None:
    print(f"tagsight: warning: {message}", file=sys.stderr)


def add_camera_options(p: argparse.ArgumentParser, without: str) -> None:
    """The --camera and --tag-size options shared by the subcommands; `without` says what happens when
    --camera is not given."""
    p.add_argument("--camera", metavar="fx,fy,cx,cy|FILE.json",
                   help='intrinsics: "fx,fy,cx,cy" or a camera file (JSON {"K": 3x3, "dist": [k1,k2,p1,p2,k3]}, '
                        f"dist optional, or OpenCV calibration YAML); {without}")
    p.add_argument("--tag-size", type=float, default=1.0, metavar="S",
                   help="side of the tag's black square, the unit of t in the poses (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tagsight",
        description="Planar-marker augmented reality: detect course AR tags, estimate pose, draw on video.",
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


def main(argv: list[str] | None = None) -> int:
    import warnings

    warnings.showwarning = _one_line_warning
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except CliError as e:
        error(str(e))
        return e.code
    except KeyboardInterrupt:
        error("interrupted")
        return 130
    except BrokenPipeError:
        # The reader went away (e.g. `| head`): stop quietly, and keep Python's exit-time flush quiet too.
        import os

        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return 0
    except (ValueError, TypeError, OSError) as e:
        error(str(e))
        return 1
