"""Stage III's nodes that no particle reached, across ranks: each such owned node's value is
the increment a virtual particle arriving there would bring, traced back along the streamline
(particles._backtrack_paths).  A path that runs into a cell of another rank's part is handed to
that cell's owner with its state at the start of the sub-step, as the particles are (migration.py),
hop after hop, and its value goes back to the node's rank at the end: the value is the same on
any number of ranks.  A sub-step runs at most half the size of the cell it starts in (the
kernel splits the rest of a path that meets faster flow or smaller cells), so it stays in the
ghost layer; only where the cells around it are much smaller still can one leave it from an
owned cell, and that path ends early (the node keeps its fallback, counted in summary.json
`empty_node_backtracks_failed`; zero in every run so far, as the particles' `halo_overruns`)."""
import numpy as np
from mpi4py import MPI

from . import particles as P
from .parallel import RunError, exchange, records

MAX_ROUNDS = 1000      # at least: every hop but the last takes a sub-step (max_substeps + 2)


def _wire(paths, rows, mesh):
    """The records of paths[rows] for another rank: the cell as its mesh id; the node's rank and
    local index go along, to send the value back."""
    keep = ("x", "g", "u0", "elapsed", "left", "hs", "node", "origin")
    return records(gcell=mesh.cell_gid[paths["cell"][rows]].astype(np.int64),
                   **{k: paths[k][rows] for k in keep})


def trace(mesh, local_cell, nodes, node_cell, V, A, A_time, dt, courant, max_sub, node_h,
          edge_kind, out):
    """Set out[i] for the owned nodes `nodes` to their paths' values (out keeps its value where a
    path ended early); returns (paths that ended early here, hand-overs from this rank: a path
    that crosses two ranks counts twice).  A collective: every rank calls it, with or without
    nodes.  local_cell maps mesh cell ids to local cells
    (migration.Migrator.local_cell)."""
    comm, d = mesh.comm, mesh.dim
    geo = (mesh.points, mesh.cells, mesh.bary, mesh.h, mesh.nbr, edge_kind, mesh.n_own_cells)
    paths = P.new_paths(len(nodes), d)
    P.backtrack_start(paths, nodes, node_cell, V, dt, courant, max_sub, mesh.points, mesh.cells,
                      mesh.bary, node_h)
    paths["node"] = np.asarray(nodes, dtype=np.int64)
    paths["origin"] = np.full(len(nodes), comm.rank, dtype=np.int32)
    values, gone, sent, crossed = [], 0, 0, False
    rounds = max(MAX_ROUNDS, max_sub + 2)
    for _ in range(rounds):
        P.backtrack_paths(paths, V, A, A_time, dt, *geo)
        st = paths["status"]
        done = st == P.DONE
        values.append(records(node=paths["node"][done], origin=paths["origin"][done],
                              out=paths["out"][done]))
        gone += int((st == P.GONE).sum())
        go = np.flatnonzero(st == P.MIGRATE)
        moving = comm.allreduce(len(go), op=MPI.SUM)
        if moving == 0:
            break
        dest = mesh.cell_owner[paths["cell"][go]]
        got = exchange(comm, dest, _wire(paths, go, mesh))
        crossed = True
        sent += len(go)
        paths = P.new_paths(len(got), d)
        for k in ("x", "g", "u0", "elapsed", "left", "hs"):
            paths[k][:] = got[k]
        paths["cell"][:] = local_cell(got["gcell"])
        paths["node"], paths["origin"] = got["node"], got["origin"]
        paths["status"][:] = P.ACTIVE
    else:
        raise RunError(f"the back-traced paths of stage III did not settle after {rounds} rounds")
    done = np.concatenate(values)
    # (every rank knows whether any path crossed: no exchange in the usual step where none did)
    back = exchange(comm, done["origin"], done) if crossed else done
    out[back["node"]] = back["out"]
    return gone, sent      # (a path that ended early counts on the rank where it ended)
