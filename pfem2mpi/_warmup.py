"""Call every numba kernel once on a two-triangle mesh (dim = 3: one tetrahedron) so that it is
compiled (or loaded from numba's on-disk cache) before any timing starts.  The kernels are
compiled per dimension (particles.DIM): a 3D run calls run(dim=3)."""
import numpy as np
from mpi4py import MPI


def run(dim=2):
    if dim == 3:
        return _run3()
    from . import particles as P
    from .mesh import EDGE_KIND, GlobalMesh, Mesh, geometry, split
    from .projection import NMOM, fit, moments

    gm = GlobalMesh(points=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
                    cells=np.array([[0, 1, 2], [0, 2, 3]]), bedges=np.array([[0, 1], [1, 2], [2, 3], [3, 0]]),
                    btag=np.array([0, 0, 0, 1]), names=["wall", "open"])
    m = geometry(Mesh(comm=MPI.COMM_SELF, **split(gm, 1)[0]))
    V = np.ones((4, 2))
    parts = P.initial_particles(m, 2, V)
    P.substeps(parts.x, parts.cell, V, 0.1, 0.25, 10, m.points, m.cells, m.bary, m.h, parts.nsub,
               parts.ntot)
    kind = np.where(m.edge_bnd >= 0, m.edge_bnd, -1).astype(EDGE_KIND)
    P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, 0.1, parts.status, V, V,
             m.points, m.cells, m.bary, m.nbr, kind, m.n_own_cells)
    out = np.empty_like(parts.v)
    P.interpolate(V, parts.x, parts.cell, m.cells, m.bary, out)
    P.correct(V, V, 0.1, parts.x, parts.cell, m.cells, m.bary, parts.v)
    P.subelement(parts.x, parts.cell, m.bary)
    P.reseed(m, parts, 1, 3, 1, V)
    parts.keep(np.ones(len(parts), dtype=bool))      # the compaction kernel, float and int
    parts.sort()                                     # the ordering and gather kernels
    P.audit(parts.x, parts.cell, m.bary, m.n_own_cells, 1e-9)
    mom = np.zeros((4, NMOM))
    moments(parts.x, parts.v - out, parts.cell, m.cells, m.bary, m.points, mom)
    fit(mom, V, np.empty_like(V), 1e-3)
    nodes = np.arange(4)
    P.backtrack(nodes, np.zeros(4, dtype=np.int64), V, V, 0.1, 0.25, 10, m.points, m.cells, m.bary,
                m.h, m.nbr, kind, np.ones(4), np.zeros((4, 2)))
    _cellops(m.cells, m.area, m.bary, V)
    _assembly(m)


def _assembly(m):
    """fem.assemble's kernels (one compilation for every dimension): AIJ with its lift, SBAIJ."""
    from . import fem
    d = m.dim
    fixed = np.zeros(len(m.points) * d, dtype=bool)
    fixed[:d] = True
    for M in (fem.assemble(m, lambda sl: fem.element_laplace(m.area[sl], m.grad[sl]), 1, 1,
                           fixed[::d], fixed[::d], lift=True)
              + (fem.assemble(m, lambda sl: fem.element_vector_mass(m.area[sl], d + 1, d), d, d,
                              fixed, fixed, symmetric=True),)):
        M.destroy()


def _run3():
    """The kernels on one tetrahedron (all faces walls but face 0, open)."""
    from types import SimpleNamespace

    from . import particles as P
    from .mesh import EDGE_KIND, LOCAL
    from .projection import fit, moments, nmom
    from .simplex import cell_geometry

    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    cells = np.array([[0, 1, 2, 3]], dtype=LOCAL)
    _, bary, _, h = cell_geometry(points, cells)
    nbr = np.full((1, 4), -1, dtype=LOCAL)
    kind = np.array([[1, 0, 0, 0]], dtype=EDGE_KIND)
    m = SimpleNamespace(points=points, cells=cells, bary=bary, h=h, nbr=nbr, n_own_cells=1,
                        n_cells=1, cell_gid=np.zeros(1, dtype=np.int64))
    V = np.ones((4, 3))
    parts = P.initial_particles(m, 2, V)
    P.substeps(parts.x, parts.cell, V, 0.1, 0.25, 10, points, cells, bary, h, parts.nsub, parts.ntot)
    P.advect(parts.x, parts.v, parts.cell, parts.nsub, parts.ntot, 0.1, parts.status, V, V,
             points, cells, bary, nbr, kind, 1)
    out = np.empty_like(parts.v)
    P.interpolate(V, parts.x, parts.cell, cells, bary, out)
    P.correct(V, V, 0.1, parts.x, parts.cell, cells, bary, parts.v)
    P.subelement(parts.x, parts.cell, bary)
    P.reseed(m, parts, 1, 3, 1, V)
    parts.keep(np.ones(len(parts), dtype=bool))
    parts.sort()
    P.audit(parts.x, parts.cell, bary, 1, 1e-9)
    mom = np.zeros((4, nmom(3)))
    moments(parts.x, parts.v - out, parts.cell, cells, bary, points, mom)
    fit(mom, V, np.empty_like(V), 1e-3)
    P.backtrack(np.arange(4), np.zeros(4, dtype=np.int64), V, V, 0.1, 0.25, 10, points, cells,
                bary, h, nbr, kind, np.ones(4), np.zeros((4, 3)))
    _cellops(cells, np.ones(1), bary, V)


def _cellops(cells, vol, bary, V):
    from . import cellops as C
    from .particles import DIM
    D, p = DIM[V.shape[1]], np.ones((len(V), 1))
    C.viscous_apply(cells, vol, bary, 1.0, V, np.empty_like(V), D)
    C.gradient_apply(cells, vol, bary, p, np.empty_like(V), D)
    C.pressure_rhs_apply(cells, vol, bary, np.ones(len(cells)), 1.0, V, p, V, np.empty_like(p), D)
