"""P1 simplices: what differs between triangles (d = 2) and tetrahedra (d = 3), and nothing else.

Everything else in pfem2mpi works on arrays that carry the dimension: points (n, d), cells
(n, d + 1), barycentric maps (n, d + 1, d + 1), neighbours across the d + 1 faces (n, d + 1).

Conventions (both dimensions):
- face k of a cell is the one opposite its vertex k; FACES[d][k] are its d vertices;
- lambda_k(x) = bary[c, k, 0] + sum_a bary[c, k, 1 + a] x_a, so grad N_k = bary[c, k, 1:];
- cells are positively oriented: counter-clockwise triangles, tetrahedra with
  det[x1 - x0, x2 - x0, x3 - x0] > 0;
- the cell size is h = (d! |K|)^(1/d) (sqrt(2 A) for a triangle, the leg of the right-angled
  corner simplex of the same measure).
"""
import math

import numpy as np

# face k = the vertices other than k, ordered so that (for a positively oriented cell) the face
# normal by the right-hand rule points out of the cell
FACES = {2: np.array([[1, 2], [2, 0], [0, 1]]),
         3: np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])}
GMSH_CELL = {2: 2, 3: 4}          # gmsh element type of the P1 cell: 3-node triangle, 4-node tet
GMSH_FACET = {2: 1, 3: 2}         # ... and of its boundary facet: 2-node line, 3-node triangle
CELL_NAME = {2: "triangle", 3: "tetrahedron"}
FACET_NAME = {2: "edge", 3: "face"}
XDMF_TOPOLOGY = {2: "Triangle", 3: "Tetrahedron"}


def dim_of(cells):
    """The dimension of a simplex mesh from its cells (n, d + 1)."""
    return cells.shape[1] - 1


def signed_measure(p):
    """Signed area / volume of the simplices with vertex coordinates p (n, d + 1, d)."""
    e = p[:, 1:, :] - p[:, :1, :]                       # (n, d, d) edge vectors from vertex 0
    d = p.shape[2]
    if d == 2:
        return 0.5 * (e[:, 0, 0] * e[:, 1, 1] - e[:, 1, 0] * e[:, 0, 1])
    return np.linalg.det(e) / math.factorial(d)


def cell_geometry(points, cells):
    """(measure (n,), bary (n, d + 1, d + 1), grad (n, d + 1, d), h (n,)) of the cells."""
    p = points[cells]                                   # (n, d + 1, d)
    d = p.shape[2]
    if d == 2:
        # the cyclic formulas: lambda_k = (a_k + b_k x + c_k y) / (2A)
        x, y = p[..., 0], p[..., 1]
        i, j = [1, 2, 0], [2, 0, 1]
        a = x[:, i] * y[:, j] - x[:, j] * y[:, i]
        b = y[:, i] - y[:, j]
        c = x[:, j] - x[:, i]
        two_a = a.sum(axis=1)
        vol = 0.5 * two_a
        bary = np.stack([a, b, c], axis=2) / two_a[:, None, None]
    else:
        # sum_k lambda_k (1, x_k) = (1, x): lambda = (M^T)^-1 (1, x) with M's rows (1, x_k)
        M = np.concatenate([np.ones(p.shape[:2] + (1,)), p], axis=2)
        bary = np.linalg.inv(M.transpose(0, 2, 1))
        vol = signed_measure(p)
    grad = bary[:, :, 1:]      # a view: the gradients are bary's linear part (no second copy)
    h = (math.factorial(d) * vol) ** (1.0 / d) if d != 2 else np.sqrt(2.0 * vol)
    return vol, bary, grad, h


def facet_keys(cells, n_nodes):
    """Sorted vertex tuples of every face (n, d + 1, d) and one int64 key per face (n, d + 1)."""
    d = dim_of(cells)
    f = np.sort(cells[:, FACES[d]], axis=2)
    key = f[..., 0].astype(np.int64)
    for a in range(1, d):
        key = key * n_nodes + f[..., a]
    return f, key


def facet_key_of(facets, n_nodes):
    """The key of facet_keys for boundary facets given by their vertices (n, d)."""
    f = np.sort(facets, axis=1)
    key = f[:, 0].astype(np.int64)
    for a in range(1, f.shape[1]):
        key = key * n_nodes + f[:, a]
    return key


def point_str(p, fmt=".4g"):
    """'(x, y)' or '(x, y, z)' for messages."""
    return "(" + ", ".join(format(float(v), fmt) for v in p) + ")"
