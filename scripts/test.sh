#!/usr/bin/env bash
# Set up (idempotent) and run the whole test suite; it ends with the 25 slowest tests, so that a
# CI log says where the time went. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh --dev
exec .venv/bin/python -m pytest -q -p no:cacheprovider --durations=25 "$@"
