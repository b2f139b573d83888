"""Shared fixtures: small meshes built with pfem2mpi's own generators, and an MPI runner."""
import os
import subprocess
import sys

import pytest
from mpi4py import MPI

from pfem2mpi import geometry
from pfem2mpi.mesh import Mesh, geometry as mesh_geometry, read_gmsh, split

HERE = os.path.dirname(__file__)
ROOT = os.path.dirname(HERE)
DATA = os.path.join(HERE, "data")


@pytest.fixture(scope="session")
def mesh_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("meshes")


def global_mesh(mesh_dir, kind, **params):
    path = os.path.join(mesh_dir, f"{kind}-{abs(hash(tuple(sorted(params.items()))))}.msh")
    if not os.path.exists(path):
        geometry.generate(kind, params, path)
    return read_gmsh(path)


def local_meshes(gm, nparts):
    """Every rank's Mesh for an nparts partition, built serially (split is pure numpy)."""
    return [mesh_geometry(Mesh(comm=MPI.COMM_SELF, **d)) for d in split(gm, nparts)]


@pytest.fixture(scope="session")
def cavity_gm(mesh_dir):
    return global_mesh(mesh_dir, "cavity", size=0.1, wall_size=0.1)


@pytest.fixture(scope="session")
def dfg_gm(mesh_dir):
    return global_mesh(mesh_dir, "dfg", size=0.05)


def _silent_exit(r):
    """The unexplained start-up failure seen on this VM (about 1 in 100 runs): mpirun reports
    that rank 0 exited with status 1, and nothing else was printed (no traceback, no pfem2mpi
    message); the run directory is left empty, so rank 0 died between creating it and writing
    case.toml (numba warm-up, mesh, partition, solver set-up).  Never seen under strace; see
    the README's Known limitations.  A rank killed by a signal (the SIGKILL test) reports
    "exited on signal", not this."""
    return (r.returncode == 1 and "exited with non-zero status" in r.stderr
            and "Exit code:    1" in r.stderr and "Traceback" not in r.stderr
            and "pfem2mpi" not in r.stderr and "pfem2mpi" not in r.stdout)


def mpirun(nranks, args, timeout=600, env=None, script=None):
    """Run `python -m pfem2mpi args` (or `python script args`) on nranks MPI ranks; returns the
    CompletedProcess.  PFEM2MPI_TEST_EXE replaces the Python executable (e.g. a wrapper that runs
    rank 0 under strace).  A silent start-up failure (_silent_exit) is retried once, with a
    warning, so that it does not hide what the test checks."""
    e = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
             OMPI_MCA_rmaps_base_oversubscribe="1")
    e.setdefault("PYTHONPATH", ROOT)
    e.update(env or {})
    run = [str(script)] if script else ["-m", "pfem2mpi"]
    exe = os.environ.get("PFEM2MPI_TEST_EXE", sys.executable)
    cmd = ["mpirun", "-n", str(nranks), "--oversubscribe", exe] + run + args
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=e, cwd=ROOT)
    if _silent_exit(r):
        import warnings
        warnings.warn(f"silent exit 1 of rank 0, retried once: {' '.join(cmd)}; its stdout: "
                      f"{r.stdout[-500:]!r}")
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=e, cwd=ROOT)
    return r
