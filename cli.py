"""raxel command line: ``raxel SUBCOMMAND ...`` (``raxel --help`` lists them).

Every package brings its commands in a ``commands`` module whose ``register(cli)`` adds them
(each command's options beside its body); this module holds the entry point, the error policy,
the progress bar and the demo's orchestration. Heavy libraries are imported inside the commands
so that ``--help`` is instant. A user error (bad file, bad option) prints one line naming the
file or option and exits with status 2 (``--debug`` shows the traceback). Ctrl-C (SIGINT) and
SIGTERM unwind the same way - every atomic writer removes its temporary ``.NAME.part`` - and exit
with 130 and 143; only SIGKILL, which no process can catch, can leave a ``.part`` behind.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import time
from pathlib import Path

USER_ERRORS = (ValueError, OSError, KeyError, argparse.ArgumentTypeError)

#: Modules whose ``register(cli)`` adds commands, in ``--help`` order (add a package's here).
COMMAND_MODULES = ("rigs.commands", "patterns.commands", "calib.pinhole.commands", "calib.intrinsic_generic.commands",
                   "calib.extrinsic_icp.commands",
                   "triangulate.commands", "examples.commands")


def progress(iterable=None, **kwargs):
    """A tqdm progress bar on stderr: shown when stderr is a terminal (``RAXEL_PROGRESS=1`` forces it
    on, ``RAXEL_PROGRESS=0`` off). Its updates also stop the work after a SIGTERM that the process
    could not raise where it was (see :func:`_on_sigterm`)."""
    import os

    from tqdm import tqdm

    class Progress(tqdm):
        def update(self, n=1):
            _raise_if_terminated()
            return super().update(n)

        def __iter__(self):
            for item in super().__iter__():
                _raise_if_terminated()
                yield item

    setting = os.environ.get("RAXEL_PROGRESS", "")
    disable = True if setting == "0" else False if setting == "1" else None   # None: off unless a terminal
    return Progress(iterable, disable=disable, leave=False, dynamic_ncols=True, **kwargs)


def parse_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` as an argparse type."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT > 0, got {text!r}")
    return w, h


class CommandLine:
    """What every ``register(cli)`` receives, and what every command body gets as ``cli``.

    commands : the ``raxel COMMAND`` subparsers (``cli.commands.add_parser(name, help=...)``)
    calib : the shared ``raxel calib METHOD`` subparsers: every calibration package adds its
        methods here (``cli.calib.add_parser("generic", help=...)``)
    simulate : the ``raxel simulate SCENE`` subparsers (set by ``rigs.commands``): a package adds
        the simulated scene its commands consume (``cli.simulate.add_parser("target", ...)``)
    progress : :func:`progress`, the progress-bar factory for long loops
    parse_size : :func:`parse_size`, the argparse type of ``WIDTHxHEIGHT`` options

    A command sets ``parser.set_defaults(func=body)``; :func:`main` calls ``body(args, cli)``.
    """

    progress = staticmethod(progress)
    parse_size = staticmethod(parse_size)

    def __init__(self, commands, calib):
        self.commands = commands
        self.calib = calib
        self.simulate = None


def _no_default(action) -> bool:
    return action.default is None or action.default is False or action.default is argparse.SUPPRESS


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default (none for flags and options without one)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text.lower() or _no_default(action) or action.nargs == 0:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return f"{text} (default: %(default)s)".lstrip()
        return text


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Give every parser the defaults-showing formatter; options without help get one for their default."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _show_defaults(sub)
        elif action.help is None and action.option_strings and action.nargs != 0 and not _no_default(action):
            action.help = "(default: %(default)s)"


def build_parser() -> tuple[argparse.ArgumentParser, CommandLine]:
    p = argparse.ArgumentParser(prog="raxel", description="Camera calibration and 3D metrology with per-pixel ray models.")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    calib = sub.add_parser("calib", help="calibrate cameras: raxel calib METHOD ... (raxel calib --help lists them)")
    cli = CommandLine(sub, calib.add_subparsers(dest="calib_command", required=True, metavar="METHOD"))
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(cli)
    importlib.import_module("capture.commands").add_show_command(cli)
    _add_demo(sub)
    importlib.import_module("capture.capture_commands").add_capture_commands(cli)  # capture patterns/latency/status/target, camera-agent
    _show_defaults(p)
    return p, cli


# ----------------------------------------------------------------------------------------------
# raxel demo: the stages are in raxel_demo.py (short stories of library calls); this runs them


def _add_demo(commands) -> None:
    s = commands.add_parser("demo", help="run the whole pipeline on the built-in simulated Pi HQ rig")
    s.add_argument("-o", "--output", default="raxel-demo", help="report folder")
    s.add_argument("--scale", type=float, default=0.125, help="camera resolution factor")
    s.add_argument("--seed", type=int, default=0, help="random seed of the simulated scene and noise")
    s.add_argument("--only", action="append", metavar="STAGE", help="run only this stage (repeatable; later stages may need earlier ones)")
    s.set_defaults(func=_cmd_demo)


def _cmd_demo(args, cli) -> int:
    import json

    from raxel_demo import DEMO_STAGES, DemoContext
    from rigs.fileio import write_json

    import math

    # every option is checked before anything is created
    known = [name for name, _ in DEMO_STAGES]
    unknown = set(args.only or []) - set(known)
    if unknown:
        raise ValueError(f"--only: unknown stage {sorted(unknown)[0]!r} (stages: {', '.join(known)})")
    if not (math.isfinite(args.scale) and 0.02 <= args.scale <= 1):
        raise ValueError(f"--scale: expected a camera resolution factor in [0.02, 1], got {args.scale}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o/--output: {out} exists and is not a folder")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"-o/--output: {parent} is a file, not a folder")
            break
    out.mkdir(parents=True, exist_ok=True)
    ctx = DemoContext(out, args.scale, args.seed)
    t_all = time.perf_counter()
    for name, stage in DEMO_STAGES:
        if args.only and name not in args.only:
            continue
        ctx.log(f"\n== {name} ==")
        t0 = time.perf_counter()
        stage(ctx)
        ctx.report["stages"].setdefault(name, {})["seconds"] = round(time.perf_counter() - t0, 2)
    ctx.report["seconds"] = round(time.perf_counter() - t_all, 2)
    write_json(out / "report.json", json.loads(json.dumps(ctx.report, default=float)))
    ctx.log(f"\ndemo finished in {ctx.report['seconds']:.1f} s; report in {out}/")
    return 0


# ----------------------------------------------------------------------------------------------


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is (like Ctrl-C), so that every ``finally`` cleans up."""


_TERMINATED = threading.Event()


def _on_sigterm(signum, frame):
    """Raise :class:`Terminated` where the main thread is. Python drops an exception raised inside
    some callbacks (e.g. a garbage-collection callback of numba), so the flag is also set: progress
    updates raise it again, and :func:`main` reports 143 even if the command ran to its end."""
    _TERMINATED.set()
    raise Terminated()


def _raise_if_terminated() -> None:
    if _TERMINATED.is_set() and threading.current_thread() is threading.main_thread():
        raise Terminated()


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush of a closed pipe is quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is no file descriptor (captured in tests)
        pass


def main(argv=None) -> int:
    parser, cli = build_parser()
    args = parser.parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread():
        _TERMINATED.clear()
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        code = int(args.func(args, cli) or 0)
        _raise_if_terminated()
        return code
    except Terminated:
        print("raxel: terminated", file=sys.stderr)
        return 143
    except BrokenPipeError:  # `raxel info ... | head`: the reader has what it wanted
        _silence_stdout()
        return 0
    except USER_ERRORS as err:
        if args.debug:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"raxel: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("raxel: interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
