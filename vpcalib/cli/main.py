"""The ``vpcalib`` command line: one sub-command per pipeline stage.

Each stage lives in ``vpcalib/cli/<name>.py`` with ``add_parser(sub)``
and ``run(args) -> int``; this file only dispatches and owns the error
boundary: bad arguments (argparse's own errors and the checked types of
:mod:`vpcalib.cli.args`), an :class:`~vpcalib.core.errors.InputError`, and
what a library still raises on bad input (a ``ValueError`` from a boundary,
``OSError``, ``MemoryError``, OpenCV's and XLA's errors, an undecodable file)
become one line on stderr and exit status 2, without a traceback;
``--debug`` (anywhere on the line) or ``VPCALIB_DEBUG=1`` re-raises instead.

The console script and ``python -m vpcalib`` enter through :func:`entry`:
after a command of :data:`FAST_EXIT` it flushes the standard streams and
ends the process with ``os._exit``, skipping the interpreter's teardown
(module and JAX object destruction, 0.2 s CPU of a ``vpcalib table``);
other commands, and :func:`main` called in-process, end normally.

Exit status: 0 success, 1 the machine's limit (:class:`MapLimitError`),
2 bad input, 3 partial (some photos failed; the output says which),
130 interrupted.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from vpcalib.cli.args import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_LIMIT, clobbered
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

#: Commands whose work is complete when ``run`` returns: no helper
#: processes or threads, every output written and closed (atomically), JAX's
#: cache entries and vpcalib's program files published synchronously; so
#: :func:`entry` may end the process without the interpreter's teardown.
FAST_EXIT = frozenset({"table"})

_ran: list = [None]  # the command the last main() dispatched (for entry)


def _load(name: str):
    try:
        return importlib.import_module(f"vpcalib.cli.{COMMANDS[name]}")
    except ModuleNotFoundError as e:
        if e.name == f"vpcalib.cli.{COMMANDS[name]}":
            return None
        raise


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are an InputError (one line, exit 2), not usage + exit."""

    def error(self, message):
        head, sep, rest = message.partition(": ")
        if head.startswith("argument ") and sep:
            field = head[len("argument "):].split("/")[0]
            raise InputError(rest, field=field)
        raise InputError(message, fix=f"see '{self.prog} --help'")

    def _get_values(self, action, arg_strings):
        # argparse drops a '--' value ('--dpi=--') and hands the option an empty list
        if action.option_strings and action.nargs is None and arg_strings == ["--"]:
            raise InputError("expected one value, got '--'", field=action.option_strings[0])
        return super()._get_values(action, arg_strings)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = Parser(
        prog="vpcalib",
        description="Calibrate the Virtual Performer hand model from photos; make pose tables and animations.")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an error (also VPCALIB_DEBUG=1; allowed after the command)")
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


_OS_FIX = {errno.ENOENT: "check the path", errno.EISDIR: "give a file, not a folder",
           errno.ENOTDIR: "a part of the path is a file, not a folder", errno.EACCES: "check the permissions",
           errno.EPERM: "check the permissions", errno.EROFS: "choose a writable place",
           errno.ENOSPC: "free disk space or choose another place", errno.ENAMETOOLONG: "use a shorter path"}


def error_line(e: BaseException) -> str | None:
    """The one line for an error a command may raise on bad input; None for anything else (a bug)."""
    if isinstance(e, InputError):
        return e.one_line()
    if isinstance(e, UnicodeDecodeError):
        return InputError(f"not a text file ({e.reason} at byte {e.start})",
                          fix="give the text (UTF-8) file the option expects").one_line()
    if isinstance(e, OSError):
        where = e.filename if e.filename is not None else None
        text = e.strerror or str(e)
        return InputError(text, path=where, fix=_OS_FIX.get(e.errno, "check the file")).one_line()
    if isinstance(e, MemoryError):
        return InputError("out of memory", fix="use smaller sizes, fewer frames, chords or steps").one_line()
    mod = type(e).__module__ or ""
    first = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
    if mod.startswith("cv2"):
        return InputError(f"OpenCV refused the input: {first}", fix="check the images and sizes").one_line()
    if "RESOURCE_EXHAUSTED" in first or "Out of memory" in first:
        return InputError("out of memory in a compiled program",
                          fix="use fewer chords, photos, frames or walkers").one_line()
    if isinstance(e, ValueError):
        return InputError(first, fix="rerun with --debug for the traceback").one_line()
    return None


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--debug" not in argv:
        return _main(argv)
    # --debug is VPCALIB_DEBUG=1 for this call: one switch for every module that reads it
    # (MediaPipe's log unfiltered: photos.detector) without importing them here
    old = os.environ.get("VPCALIB_DEBUG")
    os.environ["VPCALIB_DEBUG"] = "1"
    try:
        return _main([a for a in argv if a != "--debug"])
    finally:
        if old is None:
            os.environ.pop("VPCALIB_DEBUG", None)
        else:
            os.environ["VPCALIB_DEBUG"] = old


def _on_sigint(signum, frame):
    # as Python's own handler, and remembered: a KeyboardInterrupt raised inside a callback
    # Python ignores (JAX's gc callback) is lost, the flag is not (core.io.check_interrupt)
    import gc

    from vpcalib.core.io import note_interrupt  # lazy: the handler runs only on Ctrl-C

    note_interrupt()
    # inside a garbage-collector callback the exception would only be printed ("Exception
    # ignored in ..."), a traceback on the user's screen: the flag alone stops the run there
    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    f = frame
    while f is not None:
        if f.f_code in codes:
            return
        f = f.f_back
    raise KeyboardInterrupt


def _catch_interrupts() -> None:
    """Install :func:`_on_sigint` where Ctrl-C has Python's default handler (main thread only)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) in (signal.default_int_handler, _on_sigint):
        signal.signal(signal.SIGINT, _on_sigint)


def _main(argv: list) -> int:
    debug = os.environ.get("VPCALIB_DEBUG", "") not in ("", "0")
    _ran[0] = None
    from vpcalib.core.io import note_interrupt  # lazy: io imports nothing heavy, but keep main light

    note_interrupt(False)                   # a new run (tests call main() again in one process)
    _catch_interrupts()
    only = argv[0] if argv and argv[0] in COMMANDS else None
    name = only or ""
    try:
        # importing a stage may already compile (module-level constants)
        parser = build_parser(only)
        args = parser.parse_args(argv)
        if not getattr(args, "run", None):
            parser.print_help()
            return 0 if args.command is None else EXIT_BAD_INPUT
        name = _ran[0] = args.command
        why = clobbered(args)
        if why:
            raise InputError(why, fix="give the output another path")
        return int(args.run(args) or 0)
    except MapLimitError as e:
        if debug:
            raise
        # not bad input: the machine's limit (vpcalib.core.jit_memory)
        print(f"{_prog(name)}: error: {e}", file=sys.stderr)
        return EXIT_LIMIT
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{_prog(name)}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        line = None if debug else error_line(e)
        if line is None:
            raise
        if only and line.endswith("(fix: see 'vpcalib --help')"):
            line = line.replace("'vpcalib --help'", f"'vpcalib {only} --help'")
        print(f"{_prog(name)}: error: {line}", file=sys.stderr)
        return EXIT_BAD_INPUT


def entry(argv=None) -> None:
    """The process's entry point: :func:`main`, then exit with its status (see the module doc)."""
    rc = main(argv)
    if _ran[0] in FAST_EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


def _prog(name: str) -> str:
    return f"vpcalib {name}" if name else "vpcalib"


if __name__ == "__main__":
    entry()
