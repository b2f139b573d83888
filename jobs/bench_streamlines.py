"""Streamline-integration throughput (particle sub-steps per second, one core).

    .venv/bin/python jobs/bench_streamlines.py [--size 0.008]

Builds a DFG channel mesh (about 40k nodes with the default size), seeds 2 particles per
sub-element, and advects them through the parabolic channel profile (U_max 1.5) with the
production kernel at max CFL about 5.  Kernels are compiled before timing.
"""
import argparse
import os
import tempfile
import time

import numpy as np
from mpi4py import MPI

from pfem2mpi import geometry, particles as P
from pfem2mpi._warmup import run as warmup
from pfem2mpi.mesh import EDGE_KIND, OPEN, WALL, Mesh, geometry as mgeom, read_gmsh, split


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=float, default=0.0068)
    ap.add_argument("--cfl", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=5)
    a = ap.parse_args()
    warmup()
    path = os.path.join(tempfile.mkdtemp(), "dfg.msh")
    geometry.generate("dfg", {"size": a.size, "cylinder_size": a.size / 2, "wake_size": a.size}, path)
    m = mgeom(Mesh(comm=MPI.COMM_SELF, **split(read_gmsh(path), 1)[0]))
    x, y = m.points.T
    V = np.stack([4 * 1.5 * y * (0.41 - y) / 0.41 ** 2, 0 * y], 1)
    A = np.zeros_like(V)
    dt = a.cfl * m.h.min() / 1.5
    kind = np.where(m.edge_bnd >= 0, np.where(np.isin(m.edge_bnd, [m.names.index("outlet")]), OPEN, WALL),
                    -1).astype(EDGE_KIND)        # the dtype of boundary.BoundaryConditions.edge_kind
    parts = P.initial_particles(m, 2, V)
    total, secs = 0, 0.0
    for _ in range(a.steps):
        P.substeps(parts.x, parts.cell, V, dt, 0.25, 50, m.points, m.cells, m.bary, m.h, parts.nsub, parts.ntot)
        parts.status[:] = P.ACTIVE
        t0 = time.perf_counter()
        taken, _ = P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, dt, parts.status, V, A,
                            m.points, m.cells, m.bary, m.nbr, kind, m.n_own_cells)
        secs += time.perf_counter() - t0
        total += taken
        parts.keep(parts.status != P.OUTFLOW)
        P.reseed(m, parts, 1, 3, 1, V)
        parts.keep(np.lexsort((parts.pid, parts.cell)))
    print(f"{m.n_nodes} nodes, {m.n_cells} cells, {len(parts)} particles, dt {dt:.4g}: "
          f"{total} sub-steps in {secs:.3f} s = {total / secs / 1e6:.1f} million sub-steps/s (1 core)")


if __name__ == "__main__":
    main()
