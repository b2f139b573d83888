"""Point values of the nodal pressure during a run (forces.pressure_points: the DFG benchmarks'
Delta p between the front and the back of the cylinder), in 2D and 3D.

Each point is located once, in an owned cell of exactly one rank (the lowest rank whose owned
cells contain it); every step that rank interpolates p (P1) there and one allreduce gives every
rank all values.
"""
import numpy as np
from mpi4py import MPI

from .parallel import RunError
from .simplex import point_str


def locate(mesh, point, tol=1e-10):
    """(local owned cell, barycentric coordinates) containing `point`, or (-1, None)."""
    nco = mesh.n_own_cells
    b = mesh.bary[:nco]
    lam = b[:, :, 0] + np.einsum("cka,a->ck", b[:, :, 1:], np.asarray(point, dtype=float))
    inside = np.flatnonzero(lam.min(axis=1) >= -tol)
    if not len(inside):
        return -1, None
    c = int(inside[0])
    return c, lam[c]


class PressureProbes:
    def __init__(self, mesh, points, source="the case"):
        self.mesh = mesh
        self.points = [list(map(float, p)) for p in points]
        self.cells, self.lams, self.mine = [], [], []
        for k, p in enumerate(self.points):
            if len(p) != mesh.dim:
                raise RunError(f"{source}: forces.pressure_points[{k}] = {p} has {len(p)} "
                               f"coordinates; the mesh is {mesh.dim}D")
            c, lam = locate(mesh, p)
            rank = mesh.comm.allreduce(mesh.comm.rank if c >= 0 else mesh.comm.size, op=MPI.MIN)
            if rank == mesh.comm.size:
                raise RunError(f"{source}: forces.pressure_points[{k}] = {point_str(p, 'g')} lies "
                               "outside the mesh")
            self.cells.append(c)
            self.lams.append(lam)
            self.mine.append(rank == mesh.comm.rank)

    def values(self, p):
        """The pressure at every point (collective); p: local nodal values (nl,)."""
        out = np.zeros(len(self.points))
        for k, (c, lam, mine) in enumerate(zip(self.cells, self.lams, self.mine)):
            if mine:
                out[k] = lam @ p[self.mesh.cells[c]]
        return self.mesh.comm.allreduce(out, op=MPI.SUM)
