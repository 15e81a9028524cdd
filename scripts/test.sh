#!/usr/bin/env bash
# Set up (idempotent) and run the whole test suite (unit, integration, end-to-end in headless Chromium).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/setup.sh"
cd "$ROOT"
exec .venv/bin/python -m pytest -q -ra "$@"
