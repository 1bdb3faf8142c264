"""The ``geomprompt`` command line: one console script, one subcommand per task.

Each subcommand lives next to the code it drives, in a ``cli`` module exposing
``COMMANDS = {name: (help, add_arguments, run)}``; ``run(args) -> int``. Heavy imports happen
inside ``run`` so ``geomprompt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

#: Modules whose ``COMMANDS`` make up the CLI, in the order ``--help`` lists them.
_COMMAND_MODULES = (
    "geomprompt.models.cli",
    "geomprompt.data.cli",
    "geomprompt.training.cli",
    "geomprompt.evaluation.cli",
    "geomprompt.evaluation.routed.commands",
    "geomprompt.evaluation.alternatives.commands",
    "geomprompt.reports.cli",
    "geomprompt.benchmark.cli",
    "geomprompt.export.cli",
    "geomprompt.predict.cli",
    "geomprompt.recordings.cli",
    "geomprompt.reproduce.cli",
    "geomprompt.demo.cli",
    "geomprompt.app.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="geomprompt",
        description="Geometric prompts for frozen RGB-D segmenters when depth is missing or broken.",
    )
    from geomprompt import __version__

    parser.add_argument("--version", action="version", version=f"geomprompt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name == module_name:
                continue  # a part that is not installed in this build
            raise
        for name, (help_text, add_arguments, run) in module.COMMANDS.items():
            p = sub.add_parser(name, help=help_text, description=help_text)
            add_arguments(p)
            p.set_defaults(_run=run)
    return parser


#: Errors that carry a message for the user (our own errors subclass ValueError).
_USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError)


def _for_user(err: BaseException) -> bool:
    """Whether ``err`` carries a message for the user: our errors (``ValueError`` and file
    errors) and errors that say so (``for_user = True``, e.g. a training that stopped)."""
    return isinstance(err, _USER_ERRORS) or getattr(err, "for_user", False) is True


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0
    from geomprompt.checks import begin_command

    begin_command(args.command)  # each warning of a note at most once in this run
    try:
        return int(args._run(args) or 0)
    except ModuleNotFoundError as err:
        from geomprompt.extras import missing_extra

        message = missing_extra(err)
        if message is None or os.environ.get("GEOMPROMPT_DEBUG"):
            raise
        print(f"geomprompt {args.command}: {message}", file=sys.stderr)
        return 2
    except Exception as err:
        if not _for_user(err) or os.environ.get("GEOMPROMPT_DEBUG"):
            raise
        print(f"geomprompt {args.command}: error: {err}", file=sys.stderr)
        print("(set GEOMPROMPT_DEBUG=1 for the full traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"geomprompt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
