#!/usr/bin/env bash
# Set up what is missing, then run the default case (DFG 2D-2, Re = 100) on 2 MPI ranks.
# Extra arguments go to the solver, e.g.  ./run-default.sh --set time.end=4
# (a second run replaces the first in results/dfg_2d2: --overwrite)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
source ./setup.sh
mpirun -n 2 .venv/bin/python -m pfem2mpi cases/dfg_2d2.toml --out results/dfg_2d2 --overwrite "$@"
