#!/usr/bin/env bash
# Set up (idempotent) and launch TerrainStudio on the bundled sample_data/ at http://127.0.0.1:8000
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TS_SKIP_BROWSER=1 source "$ROOT/scripts/setup.sh"
cd "$ROOT"
exec .venv/bin/terrainstudio serve sample_data "$@"
