"""Commands that serve until stopped (``vpcalib live``, ``vpcalib view``)."""
from __future__ import annotations

import time


def wait_until_stopped(duration_s: float | None = None) -> None:
    """Block for ``duration_s`` seconds, or until Ctrl-C when it is None.

    The servers run in their own threads; this only keeps the command alive.
    Ctrl-C ends the wait quietly so that the caller can close its servers and
    print their statistics.
    """
    try:
        if duration_s is not None:
            time.sleep(max(0.0, duration_s))
        else:
            while True:
                time.sleep(3600)
    except KeyboardInterrupt:
        pass
