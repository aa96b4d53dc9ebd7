"""The ``bench`` command line: thin by design.  It parses, resolves a config and calls the same functions
the tests call.  Each subcommand is one module in ``bench/commands`` with ``add_parser`` and ``run``.

A ``UserError`` becomes one line on stderr and exit code 2; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from bench.errors import UserError


def _commands():
    import bench.commands as pkg

    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield importlib.import_module(f"bench.commands.{info.name}")


QUIET_HELP = "no progress bars or lines: print only the per-run summary lines (bench/progress.py)"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own errors: same one-line form, exit code 2
        raise UserError(message, f"see `{self.prog} --help`")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bench", description="orca-bench: conditions of a frozen diffusion model for robot control")
    parser.add_argument("--quiet", dest="global_quiet", action="store_true", help=QUIET_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for module in _commands():
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
        try:  # also after the command (`bench sweep table1 --quiet`), unless the command defines its own
            p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
        except argparse.ArgumentError:
            pass
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if not sys.stderr.isatty():  # Hugging Face's loading/saving bars are carriage-return noise in a log file
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    try:
        args, extra = build_parser().parse_known_args(argv)
        if extra:  # named with the command's own help (argparse would point at `bench --help`)
            raise UserError(f"unrecognized arguments: {' '.join(extra)}", f"see `bench {args.command} --help`")
        if args.global_quiet and hasattr(args, "quiet"):  # `bench --quiet table` is `bench table --quiet`
            args.quiet = True
        from bench.environment import check_environment
        from bench.progress import quiet_while

        check_environment()

        with quiet_while(args.global_quiet or getattr(args, "quiet", False)):  # workers inherit it (an env var)
            result = args._run(args)
        return int(result or 0)
    except UserError as e:
        print(f"bench: error: {e.problem}" + (f"\n  fix: {e.fix}" if e.fix else ""), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bench: interrupted; finished runs are kept, a rerun resumes the rest", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not _stdout_reader_gone():  # only stdout's reader leaving (`bench list | head`) is quiet
            raise
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the final flush cannot raise again
        return 141


def _stdout_reader_gone() -> bool:
    """Whether stdout is a pipe whose reading end has closed (poll reports an error on the writing end)."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))
    except (OSError, ValueError, AttributeError):  # no file descriptor (a replaced stdout), no poll
        return False


if __name__ == "__main__":
    sys.exit(main())
