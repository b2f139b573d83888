#!/usr/bin/env bash
# Set up pfem2mpi on Debian 12 (bookworm): system packages, a venv that sees them, the package.
# Safe to run again: it only installs what is missing.  Used by run-default.sh and run-tests.sh.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"

PKGS="python3-petsc4py python3-mpi4py libpetsc-real3.18-dev libmetis5 python3-numba python3-h5py-mpi
python3-gmsh gmsh python3-meshio openmpi-bin python3-scipy python3-matplotlib python3-pytest
python3-pytest-timeout python3-venv python3-setuptools python3-pip"

missing=""
for p in $PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "setup: installing Debian packages:$missing"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
fi

# Debian's stack serves /usr/bin/python3 only; the venv sees it through --system-site-packages.
# Never let pip touch numpy here: petsc4py 3.18 is built against Debian's numpy 1.24.
if [ ! -x .venv/bin/python ] || ! .venv/bin/python -c "import petsc4py" 2>/dev/null; then
  rm -rf .venv
  /usr/bin/python3 -m venv --system-site-packages .venv
fi
# (tried from / so that the source tree in the current folder does not stand in for the install)
VENV_PY="$PWD/.venv/bin/python"
if ! (cd / && "$VENV_PY" -c "import pfem2mpi" 2>/dev/null); then
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
fi

# mpirun as root (containers, CI) needs these
if [ "$(id -u)" -eq 0 ]; then
  export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
fi
# numba's cache next to the package; compile once, before any MPI run: the 2D and the 3D
# kernels (a first 3D run would otherwise compile them on rank 0 at its start, 20-30 s)
export OMPI_MCA_rmaps_base_oversubscribe=${OMPI_MCA_rmaps_base_oversubscribe:-1}
.venv/bin/python -c "from pfem2mpi import _warmup; _warmup.run(2); _warmup.run(3)"
