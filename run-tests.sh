#!/usr/bin/env bash
# Set up what is missing, then run the whole test suite (unit, MPI on 1-3 ranks, validation).
# Extra arguments go to pytest, e.g.  ./run-tests.sh -k projection
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
source ./setup.sh
.venv/bin/python -m pytest -v --timeout=900 --durations=25 -p no:cacheprovider tests "$@"
