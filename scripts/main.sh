#!/usr/bin/env bash
# Set up (idempotent) and run the main job on the embedded default pool: the curation app.
# It builds the default pool (SUMO, on first use), its BEV cache and the first planner round, then
# serves the marimo notebooks on 127.0.0.1 and prints the URL. Extra arguments go to `activead app`
# (e.g. --check to verify it comes up and exit, --no-train to skip the first planner round).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/activead app "$@"
