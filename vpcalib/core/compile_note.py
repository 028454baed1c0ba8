"""A line that says so before a stage's first big compilation.

XLA compiles a large program for seconds (minutes on a busy machine) without
any output but its own "Very slow compile?" alarm. A stage calls
:func:`compile_notice` before its first call of a big jitted program; the line
``compiling the <what> (first run only) …`` is printed unless a marker file
says this program was compiled before into the same persistent cache
(``$VPCALIB_JAX_CACHE``, :mod:`vpcalib.core._jax`). The marker is written by
the returned ``done()`` once the call has finished, so it is cheap to know
(one ``stat``) and exact unless the cache was emptied or evicted since (then
the program compiles without the line: less helpful, never wrong about the
numbers). Without a persistent cache the line always shows, without "first
run only".
"""
from __future__ import annotations

import hashlib
import os
import sys
from typing import Callable

from vpcalib import __version__
from vpcalib.core._jax import jax

__all__ = ["compile_notice", "marker_path"]


def marker_path(what: str, key: str, cache_dir: str | None = None) -> str | None:
    """The marker file for program ``key`` of stage ``what``; None without a cache.

    ``cache_dir``: the persistent compile cache; default JAX's setting.
    """
    cache = jax.config.jax_compilation_cache_dir if cache_dir is None else cache_dir
    if not cache:
        return None
    h = hashlib.sha1(f"{what}\0{key}\0{__version__}\0{jax.__version__}".encode()).hexdigest()[:20]
    return os.path.join(cache, "vpcalib-notes", h)


def compile_notice(what: str, key: str, stream=None, cache_dir: str | None = None) -> Callable[[], None]:
    """Print the compile line for ``what`` unless ``key`` is known compiled; returns ``done()``.

    Parameters
    ----------
    what : str
        What compiles, as the user reads it ("solver", "sampler", ...).
    key : str
        Everything that selects the compiled program (shapes, static
        settings); the vpcalib and JAX versions are added.
    stream : file, optional
        Where the line goes; default stderr.
    cache_dir : str, optional
        See :func:`marker_path`; ``""`` means no persistent cache.
    """
    path = marker_path(what, key, cache_dir)
    if path is not None and os.path.exists(path):
        return lambda: None
    stream = sys.stderr if stream is None else stream
    first = " (first run only)" if path is not None else ""
    stream.write(f"compiling the {what}{first} …\n")
    stream.flush()

    def done():
        if path is None:
            return
        try:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "a"):
                pass
        except OSError:
            pass  # a read-only cache only loses the note

    return done
