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


def mpirun(nranks, args, timeout=600, env=None, script=None):
    """Run `python -m pfem2mpi args` (or `python script args`) on nranks MPI ranks; returns the
    CompletedProcess.  PFEM2MPI_TEST_EXE replaces the Python executable (e.g. a wrapper that runs
    rank 0 under strace).  Nothing is retried: a failed run is a failed test."""
    e = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
             OMPI_MCA_rmaps_base_oversubscribe="1")
    e.setdefault("PYTHONPATH", ROOT)
    e.update(env or {})
    run = [str(script)] if script else ["-m", "pfem2mpi"]
    exe = os.environ.get("PFEM2MPI_TEST_EXE", sys.executable)
    cmd = ["mpirun", "-n", str(nranks), "--oversubscribe", exe] + run + args
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=e, cwd=ROOT)
