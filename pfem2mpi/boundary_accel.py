"""The acceleration the particles integrate at velocity-boundary nodes (stage I).

At a node with a Dirichlet velocity V_D the nodal formula M_L^-1 (-K V - G p) / rho does not
hold (its viscous row lacks the boundary traction), so the node needs another value.  A particle
that crosses the first cell next to the boundary integrates the material acceleration
DV/Dt = dV_D/dt + (V_D . grad) V there, interpolated between this node and the interior ones.
- At walls and lids (V_D tangent to the boundary, or zero) it is dV_D/dt + (V_D . grad_s) V_D,
  grad_s the derivative along the boundary: all from the data (zero for a wall or a uniform lid).
- Where the flow crosses the boundary (inflow, or outflow through a velocity boundary) the
  term V_n dV/dn needs the interior.  A one-sided difference for dV/dn feeds an error of the
  first interior node back with the factor V_n dt / h (tried earlier: unstable at inflow).  The
  momentum equation gives DV/Dt = (-grad p + mu Lap V) / rho without any advective gradient: the
  mean of the interior acceleration over the node's neighbours off the velocity boundary is a
  first-order extrapolation of it, with no such feedback.
With T_b = (V_D . grad_s) V_D the derivative of the data along the boundary (the surface
gradient on the boundary facets, weighted by their size), the node's value is
    a_b = dV_D/dt + T_b + chi (a_interior - dV_D/dt - T_b),   chi = min_f |V_D . n_f| / |V_D|
over the velocity-boundary facets f at the node: the data's material acceleration where V_D is
tangent (walls, lids, chi = 0; also at corners where V_D is tangent to one side), the
interior's where the flow crosses the boundary along its normal (chi = 1), linear between.
Measured on Kovasznay flow (the exact velocity on every side, crossed by the flow on two of
them, tangent on the others): see the README's verification.
"""
import numpy as np


class BoundaryAcceleration:
    """Built once per run from the local mesh and the boundary conditions."""

    def __init__(self, mesh, bc, mode):
        self.mode = mode                      # "extrapolated" or "time_derivative"
        nl = len(mesh.points)
        vel = bc.vel_nodes
        self.n_vel = len(vel)
        index = np.full(nl, -1)
        index[vel] = np.arange(len(vel))
        owned = vel < mesh.n_own_nodes
        cells = mesh.cells
        n = cells.shape[1]
        # (k, j): k indexes vel_nodes (owned), j a node off the velocity boundary in a common cell
        touch = cells[(index[cells] >= 0).any(axis=1)]         # the cells at the boundary
        pairs = np.concatenate([np.stack([touch[:, i], touch[:, j]], 1)
                                for i in range(n) for j in range(n) if i != j])
        keep = (index[pairs[:, 0]] >= 0) & (index[pairs[:, 1]] < 0)
        pairs = np.unique(pairs[keep], axis=0)
        pairs = pairs[owned[index[pairs[:, 0]]]]
        self.nb_k, self.nb_j = index[pairs[:, 0]], pairs[:, 1]
        self.nb_count = np.bincount(self.nb_k, minlength=len(vel)).astype(float)
        # velocity-boundary facets (all vertices velocity nodes): facet f of cell c lies opposite
        # its vertex f, and grad lambda_f is normal to it, pointing into the cell
        c, f = np.nonzero(mesh.nbr == -1)
        verts = np.stack([cells[c, (f + s) % n] for s in range(1, n)], 1)      # (nf, d)
        keep = (index[verts] >= 0).all(axis=1)
        c, f, verts = c[keep], f[keep], index[verts[keep]]
        g = mesh.grad[c]                                                      # (nf, n, d)
        gn = g[np.arange(len(c)), f]
        normal = -gn / np.linalg.norm(gn, axis=1)[:, None]
        size = mesh.area[c] * np.linalg.norm(gn, axis=1)     # facet measure / d
        proj = np.eye(mesh.dim) - normal[:, :, None] * normal[:, None, :]
        # surface gradients P grad lambda_j of the facet's vertices j, in the order of verts
        sg = np.stack([np.einsum("fd,fde->fe", g[np.arange(len(c)), (f + s) % n], proj)
                       for s in range(1, n)], 1)
        # one row per (velocity node on the facet, facet)
        rep = np.repeat(np.arange(len(c)), n - 1)
        self.f_node = verts.ravel()
        self.f_verts, self.f_sg, self.f_normal = verts[rep], sg[rep], normal[rep]
        self.f_w = size[rep]
        self.f_wsum = np.bincount(self.f_node, self.f_w, minlength=len(vel))

    def crossing(self, VD):
        """chi per velocity node: min over its boundary facets of |V_D . n_f| / |V_D|."""
        speed = np.linalg.norm(VD, axis=1)
        vn = np.abs((VD[self.f_node] * self.f_normal).sum(axis=1))
        chi = np.ones(self.n_vel)
        np.minimum.at(chi, self.f_node, vn / np.maximum(speed[self.f_node], 1e-300))
        chi[speed == 0.0] = 0.0
        return chi

    def along(self, VD):
        """T_b = (V_D . grad_s) V_D, the facet-size weighted mean over the node's facets."""
        vb = VD[self.f_node]                                      # (rows, d)
        rate = np.einsum("rd,rjd->rj", vb, self.f_sg)             # V_D(b) . P grad lambda_j
        t = np.einsum("rj,rjd->rd", rate, VD[self.f_verts]) * self.f_w[:, None]
        out = np.zeros_like(VD)
        np.add.at(out, self.f_node, t)
        has = self.f_wsum > 0
        out[has] /= self.f_wsum[has, None]
        return out

    def __call__(self, a_interior, VD0, VD1, dt):
        """(len(vel_nodes), d): the acceleration at the velocity-boundary nodes (rows of owned
        nodes; the others are the ghost update's), a_interior (local nodes, d) the acceleration
        the particles integrate at the interior nodes, ghost values current."""
        a_t = (VD1 - VD0) / dt
        if self.mode == "time_derivative":
            return a_t
        mean = np.zeros_like(a_t)
        np.add.at(mean, self.nb_k, a_interior[self.nb_j])
        has = self.nb_count > 0
        mean[has] /= self.nb_count[has, None]
        VD = 0.5 * (VD0 + VD1)
        data = a_t + self.along(VD)
        chi = np.where(has, self.crossing(VD), 0.0)[:, None]
        return data + chi * (mean - data)
