"""Boundary conditions keyed by gmsh physical name, evaluated on the local nodes.

- `velocity = [vx, vy]` (2D) or `[vx, vy, vz]` (3D): Dirichlet velocity (wall, lid, inflow); particles that reach such a
  boundary are held inside the domain.
- `pressure = p`: open boundary with Dirichlet pressure (outlet); particles that cross it leave
  and are counted as outflow.

A node on several velocity boundaries takes the value of the one listed last in the case file.
"""
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from .expr import evaluate_at, variables
from .mesh import EDGE_KIND, OPEN, WALL
from .parallel import RunError, raise_first


@dataclass
class BoundaryConditions:
    vel_nodes: np.ndarray     # local nodes with Dirichlet velocity
    vel_expr: list            # per entry of vel_nodes: index into exprs
    exprs: list               # [(vx, vy)] or [(vx, vy, vz)]
    vel_names: list           # the boundary name of each entry of exprs
    p_nodes: np.ndarray       # local nodes with Dirichlet pressure
    p_expr: list              # [(expr, selection of p_nodes)]
    p_names: list             # the boundary name of each entry of p_expr
    edge_kind: np.ndarray     # (ncl, d + 1) WALL / OPEN of boundary facets, -1 inside (EDGE_KIND)
    pinned: bool              # no pressure boundary: one node's pressure fixed to 0
    source: str = "the case"  # the case file, for messages

    def velocity(self, mesh, t):
        """(len(vel_nodes), d) Dirichlet velocity at time t."""
        pts = mesh.points[self.vel_nodes]
        out = np.zeros((len(self.vel_nodes), mesh.dim))
        for k, exprs in enumerate(self.exprs):
            sel = self.vel_expr == k
            for a, e in enumerate(exprs):
                out[sel, a] = evaluate_at(e, pts[sel], t)
        return out

    def pressure(self, mesh, t):
        pts = mesh.points[self.p_nodes]
        out = np.zeros(len(self.p_nodes))
        for expr, sel in self.p_expr:
            out[sel] = evaluate_at(expr, pts[sel], t)
        return out

    @property
    def time_dependent(self):
        """Whether any boundary value depends on t (then its finiteness is checked every step)."""
        texts = [e for pair in self.exprs for e in pair] + [e for e, _ in self.p_expr]
        return any("t" in variables(e) for e in texts if isinstance(e, str))

    def check_velocity(self, comm, mesh, values, t):
        """Collective: RunError on every rank if a Dirichlet velocity is not finite."""
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        first = None
        if len(bad):
            i = bad[np.argmin(mesh.node_mid[self.vel_nodes[bad]])]
            k, c = self.vel_expr[i], int(np.isfinite(values[i, 0]))   # the first bad component
            first = (int(mesh.node_mid[self.vel_nodes[i]]),
                     _not_finite(self.source, f"boundary.{self.vel_names[k]}.velocity[{c}]",
                                 self.exprs[k][c], mesh.points[self.vel_nodes[i]], t))
        raise_first(comm, first)

    def check_pressure(self, comm, mesh, values, t):
        """Collective: RunError on every rank if a Dirichlet pressure is not finite."""
        bad = np.flatnonzero(~np.isfinite(values))
        first = None
        if len(bad):
            i = bad[np.argmin(mesh.node_mid[self.p_nodes[bad]])]
            # the boundary listed last wins at a shared node (as in pressure())
            k = max(k for k, (_, sel) in enumerate(self.p_expr) if sel[i])
            first = (int(mesh.node_mid[self.p_nodes[i]]),
                     _not_finite(self.source, f"boundary.{self.p_names[k]}.pressure",
                                 self.p_expr[k][0], mesh.points[self.p_nodes[i]], t))
        raise_first(comm, first)

    def vel_dof_mask(self, n_local_nodes, d):
        mask = np.zeros(d * n_local_nodes, dtype=bool)
        for a in range(d):
            mask[d * self.vel_nodes + a] = True
        return mask

    def p_mask(self, n_local_nodes):
        mask = np.zeros(n_local_nodes, dtype=bool)
        mask[self.p_nodes] = True
        return mask


def _not_finite(source, key, expr, point, t):
    at = ", ".join(f"{v:.6g}" for v in point)
    names = ", ".join("xyz"[:len(point)])
    return f"{source}: {key} = {expr!r} is not finite at ({names}) = ({at}) at t = {t:g}"


def require_finite(comm, values, points, ids, source, key, exprs, t):
    """Collective: RunError on every rank if a row of values (n, c) is not finite; the message
    names the expression exprs[c] of the first bad component at the point of smallest id."""
    values = values.reshape(len(values), -1)
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    first = None
    if len(bad):
        i = bad[np.argmin(ids[bad])]
        c = int(np.flatnonzero(~np.isfinite(values[i]))[0])
        first = (int(ids[i]), _not_finite(source, f"{key}[{c}]" if len(exprs) > 1 else key,
                                          exprs[c], points[i], t))
    raise_first(comm, first)


def check_names(names, case, where="the mesh"):
    """Every [boundary.<name>] of the case is a physical group of the mesh, and every physical
    group has a condition."""
    given = case["boundary"]
    src = case.get("source", "the case")
    missing = [n for n in given if n not in names]
    if missing:
        raise RunError(f"{src}: boundary {missing} named in the case is not a physical group of "
                       f"{where}; the mesh has {names}")
    unset = [n for n in names if n not in given]
    if unset:
        raise RunError(f"{src}: mesh boundary {unset} of {where} has no condition in the case; "
                       f"add [boundary.{unset[0]}] with velocity or pressure")


def setup(mesh, case):
    """Match the case's boundaries with the mesh's physical names and build the node sets."""
    names = mesh.names
    given = case["boundary"]
    check_names(names, case)

    nl = len(mesh.points)
    which = np.full(nl, -1, dtype=np.int64)
    exprs, vel_names = [], []
    for name, bc in given.items():
        if "velocity" in bc:
            exprs.append(tuple(bc["velocity"]))
            vel_names.append(name)
            which[mesh.boundary_nodes(name)] = len(exprs) - 1
    vel_nodes = np.flatnonzero(which >= 0)

    p_nodes_all, p_expr, p_names = [], [], []
    for name, bc in given.items():
        if "pressure" in bc:
            p_nodes_all.append(mesh.boundary_nodes(name))
    p_nodes = np.unique(np.concatenate(p_nodes_all)) if p_nodes_all else np.zeros(0, dtype=np.int64)
    for name, bc in given.items():
        if "pressure" in bc:
            p_expr.append((bc["pressure"], np.isin(p_nodes, mesh.boundary_nodes(name))))
            p_names.append(name)

    # with no pressure boundary anywhere the pressure is fixed at mesh (file) node 0, whatever
    # the rank count (every local copy of it)
    has_p = mesh.comm.allreduce(len(p_nodes) > 0, op=MPI.LOR)
    pinned = not has_p
    if pinned:
        zero = np.flatnonzero(mesh.node_mid == 0)
        p_nodes = zero.astype(np.int64)
        p_expr = [(0.0, np.ones(len(zero), dtype=bool))]
        p_names = ["(pinned node)"]

    kind = np.full(mesh.edge_bnd.shape, -1, dtype=EDGE_KIND)
    for b, name in enumerate(names):
        sel = mesh.edge_bnd == b
        kind[sel] = OPEN if "velocity" not in given[name] else WALL
    bc = BoundaryConditions(vel_nodes, which[vel_nodes], exprs, vel_names, p_nodes, p_expr, p_names,
                            kind, pinned, case.get("source", "the case"))
    # every boundary value at t = 0 (those that depend on t are checked again every step)
    bc.check_velocity(mesh.comm, mesh, bc.velocity(mesh, 0.0), 0.0)
    bc.check_pressure(mesh.comm, mesh, bc.pressure(mesh, 0.0), 0.0)
    return bc

