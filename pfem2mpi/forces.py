"""Forces on a boundary by the consistent volume-integral (reaction) method, and their statistics.

With w the P1 function equal to 1 on the boundary's nodes and 0 elsewhere, the force the fluid
exerts on the boundary, component k, is

    F_k = - int rho (du/dt + u . grad u)_k w  -  int sigma_kb dw/dx_b,   sigma = -p I + mu (grad u + grad u^T)

(the momentum equation tested with w e_k).  Only the cells touching the boundary contribute;
each rank sums its owned cells and the totals are reduced.  This is John's / the DFG benchmark's
recommended way: it converges at the rate of the velocity, unlike a pointwise surface traction.
"""
import numpy as np
from mpi4py import MPI


class ForceBoundary:
    def __init__(self, mesh, nodes):
        w = np.zeros(len(mesh.points))
        w[nodes] = 1.0
        own = np.arange(mesh.n_own_cells)
        cw = w[mesh.cells[own]]
        self.cells = own[cw.any(axis=1)]
        self.w = cw[cw.any(axis=1)]                            # (nc, 3)
        self.gradw = np.einsum("ci,cia->ca", self.w, mesh.grad[self.cells])
        self.mesh = mesh

    def force(self, V1, V0, p1, rho, mu, dt):
        """Force (fx, fy) from the end-of-step velocity V1, the previous V0 and pressure p1."""
        m = self.mesh
        c = self.cells
        area = m.area[c]
        cn = m.cells[c]
        u = V1[cn]                                             # (nc, 3, 2)
        dudt = (V1[cn] - V0[cn]) / dt
        gu = np.einsum("cja,cjb->cab", u, m.grad[c])           # (grad u)_ab = du_a/dx_b
        mass = area[:, None, None] / 12.0 * (np.ones((3, 3)) + np.eye(3))
        mu_w = np.einsum("ci,cij->cj", self.w, mass)           # int w N_j
        inertia = np.einsum("cj,cja->ca", mu_w, dudt)
        mu_u = np.einsum("cj,cjb->cb", mu_w, u)                # int w u_b
        convect = np.einsum("cb,cab->ca", mu_u, gu)            # int w (u . grad u)_a
        pm = p1[cn].mean(axis=1)
        sigma = mu * (gu + gu.transpose(0, 2, 1))
        sigma[:, 0, 0] -= pm
        sigma[:, 1, 1] -= pm
        stress = np.einsum("cab,cb->ca", sigma, self.gradw) * area[:, None]
        f = -(rho * (inertia + convect) + stress).sum(axis=0)
        return m.comm.allreduce(f, op=MPI.SUM)


def statistics(t, cd, cl, t_from, ref_velocity, ref_length):
    """Force statistics over t >= t_from: means, maxima, amplitudes ((max - min) / 2), Strouhal."""
    t, cd, cl = map(np.asarray, (t, cd, cl))
    sel = t >= t_from
    out = {"window": [float(t_from), float(t[-1]) if len(t) else None], "samples": int(sel.sum())}
    if sel.sum() < 2:
        return out
    t, cd, cl = t[sel], cd[sel], cl[sel]
    out.update(cd_mean=float(cd.mean()), cd_max=float(cd.max()), cd_min=float(cd.min()),
               cd_amplitude=float(0.5 * (cd.max() - cd.min())), cl_mean=float(cl.mean()),
               cl_max=float(cl.max()), cl_min=float(cl.min()),
               cl_amplitude=float(0.5 * (cl.max() - cl.min())))
    f = frequency(t, cl)
    out["frequency"] = f
    out["strouhal"] = None if f is None else float(f * ref_length / ref_velocity)
    return out


def frequency(t, signal):
    """Mean frequency from the upward mean-crossings of a signal (linear interpolation);
    None with fewer than two full periods."""
    s = signal - signal.mean()
    i = np.flatnonzero((s[:-1] < 0) & (s[1:] >= 0))
    if len(i) < 3:
        return None
    tc = t[i] - s[i] * (t[i + 1] - t[i]) / (s[i + 1] - s[i])
    return float((len(tc) - 1) / (tc[-1] - tc[0]))
