"""Write the exports that ship inside the package (``vpcalib/data/programs``).

A cold ``vpcalib table`` traces and lowers its solver (~1 s of a ~3.5 s start
on 2 cores) before XLA compiles it. The traced program depends only on
``vpcalib/core``'s sources and the installed JAX (:mod:`vpcalib.core.aot`), so
it can ship with the package: a cold start whose key matches reads it instead.

Run this after editing anything under ``vpcalib/core`` (the test
``tests/test_aot_shipped.py`` fails until then)::

    python scripts/ship_programs.py

It runs ``vpcalib table --chords builtin --params paper`` in a fresh process on
an empty compile cache, keeps the exports that run wrote (all of ``vpcalib.core``:
the table solver, one per batch size the built-in library needs), replaces the
folder's old ones, and writes ``manifest.json`` (the core sources' digest and the
versions the keys were made with). Only the StableHLO ships, never a compiled
executable: XLA:CPU compiles for the CPU it runs on.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vpcalib.core import aot  # noqa: E402

#: The command whose programs ship (what a new user runs first; docs/motion.md).
COMMAND = ["table", "--chords", "builtin", "--params", "paper"]


def versions() -> dict:
    """What, besides the core sources, the shipped keys depend on."""
    import jax
    import jaxlib
    import numpy as np

    from vpcalib import __version__

    return {"vpcalib": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "numpy": np.__version__, "backend": jax.default_backend(),
            "x64": bool(jax.config.jax_enable_x64)}


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="vpcalib-ship-") as tmp:
        cache = Path(tmp) / "cache"
        env = dict(os.environ, VPCALIB_JAX_CACHE=str(cache), PYTHONPATH=str(ROOT))
        subprocess.run([sys.executable, "-m", "vpcalib", *COMMAND, "--out", str(Path(tmp) / "t.json")],
                       env=env, check=True, stdout=subprocess.DEVNULL)
        made = sorted(Path(aot.program_dir(str(cache))).glob("*.jaxexport"))
        if not made:
            print("no export was written (is the compile cache off?)", file=sys.stderr)
            return 1
        aot.SHIPPED.mkdir(parents=True, exist_ok=True)
        for old in aot.SHIPPED.glob("*.jaxexport"):
            old.unlink()
        for p in made:
            shutil.copyfile(p, aot.SHIPPED / p.name)
    manifest = {"core_digest": aot.source_digest(aot.CORE),
                "versions": versions(), "command": "vpcalib " + " ".join(COMMAND),
                "programs": [p.name for p in made]}
    (aot.SHIPPED / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    size_kb = sum(p.stat().st_size for p in aot.SHIPPED.glob("*.jaxexport")) / 1e3
    print(f"wrote {len(made)} program(s), {size_kb:.0f} kB, to {aot.SHIPPED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
