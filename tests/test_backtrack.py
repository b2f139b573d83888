"""backtrack.trace across ranks: every owned node of a rectangle traced back through a vortex
with a drift (paths of up to several cells, many crossing the partition) gives the values of the
1-rank run on 3 ranks, with no path lost; also with sub-steps a whole cell long (substep_courant
1), where before the sub-step splitting of _backtrack_paths 8 of 787 paths left the ghost layer
on 3 ranks and kept their fallback (values off by 100 from the 1-rank ones)."""
import json

import numpy as np
import pytest

from conftest import mpirun

SCRIPT = """
import json, sys
import numpy as np
from mpi4py import MPI
from pfem2mpi import backtrack, geometry
from pfem2mpi.mesh import EDGE_KIND, Mesh, geometry as mesh_geometry, read_gmsh, split
from pfem2mpi.migration import Migrator
from pfem2mpi.solver import Nodal

comm = MPI.COMM_WORLD
path, dt, courant = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
if comm.rank == 0:
    geometry.generate("rectangle", {"size": 0.04}, path)
comm.Barrier()
gm = read_gmsh(path)
m = mesh_geometry(Mesh(comm=comm, **split(gm, comm.size)[comm.rank]))
x = m.points
V = np.stack([0.3 - (x[:, 1] - 0.5), 0.2 + (x[:, 0] - 0.5)], axis=1)
A = np.stack([np.sin(3 * x[:, 0]), np.cos(2 * x[:, 1])], axis=1)
A_time = np.stack([x[:, 1], -x[:, 0]], axis=1)
kind = np.where(m.edge_bnd >= 0, 0, -1).astype(EDGE_KIND)
h = Nodal(m, 1)                       # as the solver's node_h: the owner's value on every ghost
h.a[:] = np.inf
np.minimum.at(h.a[:, 0], m.cells.ravel(), np.repeat(m.h, 3))
h.update()
node_cell = np.zeros(len(x), dtype=np.int64)
node_cell[m.cells[::-1].ravel()] = np.repeat(np.arange(len(m.cells))[::-1], 3)
nodes = np.arange(m.n_own_nodes, dtype=np.int64)
out = np.full((len(x), 2), -99.0)
gone, sent = backtrack.trace(m, Migrator(m).local_cell, nodes, node_cell, V, A, A_time, dt,
                             courant, 200, h.a[:, 0].copy(), kind, out)
got = comm.gather((m.node_mid[:m.n_own_nodes].tolist(), out[:m.n_own_nodes].tolist()), root=0)
totals = comm.allreduce(np.array([gone, sent]))
if comm.rank == 0:
    res = np.zeros((len(gm.points), 2))
    for mid, o in got:
        res[mid] = o
    print("RESULT", json.dumps({"gone": int(totals[0]), "sent": int(totals[1]),
                                "values": res.tolist()}))
"""


def _trace(tmp_path, n, dt, courant):
    script = tmp_path / "bt.py"
    script.write_text(SCRIPT)
    r = mpirun(n, [str(tmp_path / f"rect{n}.msh"), str(dt), str(courant)], timeout=300,
               script=script, env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))
    res = json.loads(line[len("RESULT "):])
    return res["gone"], res["sent"], np.array(res["values"])


@pytest.mark.mpi
@pytest.mark.parametrize("dt, courant", [(0.5, 0.25), (2.0, 1.0)])
def test_backtrack_on_3_ranks_equals_1_rank(tmp_path, dt, courant):
    g1, s1, v1 = _trace(tmp_path, 1, dt, courant)
    g3, s3, v3 = _trace(tmp_path, 3, dt, courant)
    assert g1 == s1 == 0 and g3 == 0
    assert s3 > 50                                    # measured 133 / 379 hand-overs
    assert (v1 != -99.0).all() and np.abs(v1).max() > 0.1
    assert np.abs(v3 - v1).max() < 1e-12              # measured 5e-15
