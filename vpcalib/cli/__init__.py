"""The ``vpcalib`` command line: one module per pipeline stage.

Each ``vpcalib/cli/<stage>.py`` has ``add_parser(sub)`` and ``run(args) -> int``
and does no work of its own: it parses, calls the stage's library function and
prints. :mod:`vpcalib.cli.main` dispatches and owns the error boundary.
"""
from vpcalib.cli.main import main

__all__ = ["main"]
