"""The ``vpcalib`` command line: one sub-command per pipeline stage.

Each stage lives in ``vpcalib/cli/<name>.py`` with ``add_parser(sub)``
and ``run(args) -> int``; this file only dispatches, and turns an
:class:`~vpcalib.core.errors.InputError` (or any ``ValueError`` from a boundary)
into one line on stderr and exit status 2, without a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from vpcalib.core.errors import InputError
from vpcalib.core.jit_memory import MapLimitError

#: Sub-commands, in pipeline order, and the module that implements each.
COMMANDS = {
    "synth": "synth",
    "board": "board",
    "camera": "camera",
    "annotate": "annotate",
    "measure": "measure",
    "locate": "locate",
    "calibrate": "calibrate",
    "sample": "sample",
    "summarize": "summarize",
    "table": "table",
    "voicing": "voicing",
    "animate": "animate",
    "live": "live",
    "view": "view",
    "export": "export",
    "report": "report",
    "demo": "demo",
    "study": "study",
}


def _load(name: str):
    try:
        return importlib.import_module(f"vpcalib.cli.{COMMANDS[name]}")
    except ModuleNotFoundError as e:
        if e.name == f"vpcalib.cli.{COMMANDS[name]}":
            return None
        raise


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vpcalib",
        description="Calibrate the Virtual Performer hand model from photos; make pose tables and animations.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        # Only the chosen command's module is imported: heavy stages
        # (OpenCV, matplotlib, emcee) stay out of the others' start-up.
        if only is not None and name != only:
            sub.add_parser(name, add_help=False)
            continue
        mod = _load(name)
        if mod is not None:
            mod.add_parser(sub)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    only = argv[0] if argv and argv[0] in COMMANDS else None
    name = only or "vpcalib"
    try:
        # importing a stage may already compile (module-level constants)
        parser = build_parser(only)
        args = parser.parse_args(argv)
        if not getattr(args, "run", None):
            parser.print_help()
            return 0 if args.command is None else 2
        name = args.command
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"vpcalib {name}: error: {e.one_line()}", file=sys.stderr)
        return 2
    except MapLimitError as e:
        # not bad input: the machine's limit (vpcalib.core.jit_memory)
        print(f"vpcalib {name}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"vpcalib {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
