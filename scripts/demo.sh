#!/usr/bin/env bash
# Set up (scripts/setup.sh) and run the main job on the built-in default.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
if .venv/bin/vpcalib demo --help >/dev/null 2>&1; then
  exec .venv/bin/vpcalib demo --out demo_out "$@"
else
  exec .venv/bin/vpcalib table --chords builtin --params paper --out demo_out/table.json "$@"
fi
