#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The browser tests (report, annotate page, live viewer) drive Debian's headless
# Chromium, the page ones through Selenium and chromium-driver.
if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing chromium and chromium-driver for the browser tests (apt-get) ..."
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver; } \
      >/dev/null 2>&1 || echo "could not install chromium/chromium-driver: the browser tests will fail" >&2
  else
    echo "chromium or chromedriver missing (apt-get install chromium chromium-driver): the browser tests will fail" >&2
  fi
fi
export MPLBACKEND=Agg
# One pytest worker per core (at most 4: each holds its own JAX programs, a few
# GiB), a test file per worker (--dist loadfile) so a file's fixtures and
# compiled programs are built once. Workers share the persistent compile cache,
# which is safe for concurrent writers (issue 25). VPCALIB_TEST_WORKERS=0 runs
# in one process.
workers=${VPCALIB_TEST_WORKERS:-$(nproc 2>/dev/null || echo 2)}
[ "$workers" -gt 4 ] && workers=4
run() { .venv/bin/python -m pytest -p no:cacheprovider -n "$workers" --dist loadfile --durations=10 "$@"; }
if [ "$#" -gt 0 ]; then
  run "$@"          # your selection, e.g. -m "not slow" (the default tier) or a file
  exit
fi
# Everything, in two tiers: the default tier, then the end-to-end tier
# (@pytest.mark.slow: the demo, the sampler through the CLI, studies on Dask,
# browsers, all real photos), each timed.
t0=$SECONDS
run -m "not slow"
t1=$SECONDS
run -m slow
t2=$SECONDS
echo "default tier $((t1 - t0)) s, slow tier $((t2 - t1)) s, all $((t2 - t0)) s"
