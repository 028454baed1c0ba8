"""Regenerate reports/example/ from the demo (small, compressed PNGs).

    python scripts/make_example_report.py [--small] [--seed 0] [--work /tmp/vpcalib_example]

Runs the demo (full size unless --small) into a scratch folder, then builds
the report into reports/example/ with the figures linked (figures/*.png, so
a visitor can browse them on the repository site) next to report.html and
report.pdf, and copies the demo's summary.json (headline numbers, settings,
stage timings). Checks the total stays under 3 MB.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_BYTES = 3_000_000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="reduced demo (quick check of this script)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="/tmp/vpcalib_example", help="scratch folder for the demo run")
    ap.add_argument("--out", default=str(ROOT / "reports" / "example"))
    ap.add_argument("--reuse", action="store_true",
                    help="only rebuild reports/example from the files of an earlier --work run")
    a = ap.parse_args(argv)

    from vpcalib.core.io import write_json
    from vpcalib.demo.pipeline import STAGES, DemoSettings, format_result, run_demo
    from vpcalib.report.build import build_report

    s = DemoSettings.small(a.seed) if a.small else DemoSettings.full(a.seed)
    t0 = time.perf_counter()
    if a.reuse:
        f = json.loads((Path(a.work) / "summary.json").read_text())["files"]
    else:
        res = run_demo(a.work, s, stages=STAGES)
        print(format_result(res))
        f = res.files
    out = Path(a.out)
    if out.exists():
        shutil.rmtree(out)
    rep = build_report(out, measurements=f.get("measurements"), calibration=f.get("calibration"),
                       posterior=f.get("posterior"), chain=f.get("chain"), truth=f.get("truth"),
                       table=f.get("table"), frames=f.get("frames"), photos=f.get("photos"),
                       progression=s.progression, embed=False,
                       title="vpcalib example report (demo, built-in synthetic player)")
    summary = json.loads((Path(a.work) / "summary.json").read_text())
    summary["files"] = {k: str(Path(v).resolve().relative_to(Path(a.work).resolve()))
                        if Path(v).resolve().is_relative_to(Path(a.work).resolve()) else v
                        for k, v in summary["files"].items()}
    summary["regenerate"] = "python scripts/make_example_report.py" + (" --small" if a.small else "")
    write_json(out / "summary.json", summary, "demo_summary")
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"wrote {out}: {len(rep.figures)} figures, {total / 1e6:.2f} MB, "
          f"{time.perf_counter() - t0:.0f} s in all")
    if total > MAX_BYTES:
        print(f"error: {out} is {total / 1e6:.2f} MB (limit {MAX_BYTES / 1e6:.0f} MB)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
