"""The ``cml`` command line.

Each subcommand lives in its own module, imported only when that subcommand runs, with
``add_arguments(parser)`` and ``run(args) -> int``. This module is the one place that
composes the kernel with the feature and sensor packages.

:func:`main` is the one error boundary of every subcommand. Errors caused by the user's
input print one line on stderr and exit with code 2: the project's own
(:class:`~cmlkernel.errors.CmlError`), an ``OSError`` (an output folder that is a file,
sits under a file or is not writable; a file that cannot be read) naming its path, a file
that is not text (``UnicodeDecodeError``) and a ``MemoryError``, both naming the input
files of the command. A closed output pipe (``cml run ... | head -3``) ends the command
quietly with code 0; an interrupt exits with code 130.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

from cmlkernel.errors import CmlError

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("sensors.sim.command", "run the built-in demo loop and write its outputs"),
    "simulate": ("sensors.sim.command", "run a scenario file (YAML/TOML) and write outputs"),
    "cross-check": ("cmlkernel.smoothing_command",
                    "cross-check a run record with GTSAM smoothing (batch LM and iSAM2)"),
    "nees": ("sensors.sim.nees_command", "Monte Carlo consistency (NEES) study of a scenario"),
    "bench": ("sensors.sim.bench_command", "run every benchmark scenario and tabulate results"),
    "run": ("sensors.logs.command",
            "run CML on a real log (victoria-park, utias, carmen, urg, rosbag, sonar_uci)"),
    "scanmatch": ("sensors.scanmatch.command",
                  "scan-matching baseline (distance transform + simplex, ICP) on a log"),
    "regions": ("sensors.regions_command",
                "stochastic obstacle-region map of a quasi-static scenario (paper 000)"),
    "explore": ("sensors.sim.explore_command",
                "explore a scenario's path, then return to the start on the CML estimate"),
}


def _load(name: str) -> ModuleType:
    module = importlib.import_module(COMMANDS[name][0])
    import features  # noqa: F401  - registers the built-in feature types

    return module


def build_parser(load: Sequence[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cml", description="Concurrent mapping and "
                                     "localization (2-D EKF SLAM) with cmlkernel.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    parser.add_argument("--blas-threads", type=int, default=1, metavar="N",
                        help="BLAS threads (default 1: the filter's matrices are small, and "
                             "more threads only contend)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if load is None or name in load:
            mod = _load(name)
            adder = getattr(mod, f"add_{name.replace('-', '_')}_arguments", None) or \
                mod.add_arguments
            adder(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # only the chosen subcommand's module is imported
    chosen = next((a for a in argv if a in COMMANDS), None)
    parser = build_parser(load=[chosen] if chosen else [])
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    mod = _load(args.command)
    runner = getattr(mod, f"run_{args.command.replace('-', '_')}", None) or mod.run
    from threadpoolctl import threadpool_limits

    try:
        with threadpool_limits(limits=max(1, args.blas_threads)):
            code = int(runner(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the boundary
        return code
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except CmlError as e:
        return _fail(args.command, str(e))
    except KeyboardInterrupt:
        print(f"cml {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        return _fail(args.command, describe_os_error(e))
    except UnicodeDecodeError as e:
        return _fail(args.command, f"{_inputs(args)}: not UTF-8 text (byte "
                     f"0x{e.object[e.start]:02x} at offset {e.start})")
    except MemoryError:
        return _fail(args.command, f"{_inputs(args)}: out of memory (the input asks for more "
                     "than this machine holds; see the resource limits, --force)")


def _fail(command: str, message: str) -> int:
    """Print ``message`` as the command's one error line; exit code 2."""
    try:
        print(f"cml {command}: error: {' '.join(message.split())}", file=sys.stderr)
    except BrokenPipeError:  # pragma: no cover - stderr closed as well
        pass
    return 2


def _quiet_broken_pipe() -> int:
    """The reader of stdout went away: point stdout at /dev/null so the interpreter's
    final flush does not fail again, and exit quietly."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # pragma: no cover - stdout without a descriptor
        pass
    return 0


def describe_os_error(e: OSError) -> str:
    """``path: reason`` of an ``OSError`` (both paths of a failed rename)."""
    reason = e.strerror or type(e).__name__
    paths = [str(p) for p in (e.filename, e.filename2) if p is not None]
    if not paths:
        return str(e) or reason
    return f"{' -> '.join(paths)}: {reason}"


def _inputs(args: argparse.Namespace) -> str:
    """The input files named on the command line (the paths that exist as files), or
    ``<input>`` when there are none."""
    found = []
    for key, value in sorted(vars(args).items()):
        if key == "out" or not isinstance(value, (str, Path)):
            continue
        try:
            if Path(value).is_file():
                found.append(str(value))
        except (OSError, ValueError):
            continue
    return ", ".join(found) or "<input>"

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
