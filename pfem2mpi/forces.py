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

from .fem import element_mass


class ForceBoundary:
    def __init__(self, mesh, nodes):
        w = np.zeros(len(mesh.points))
        w[nodes] = 1.0
        own = np.arange(mesh.n_own_cells)
        cw = w[mesh.cells[own]]
        self.cells = own[cw.any(axis=1)]
        self.w = cw[cw.any(axis=1)]                            # (nc, d + 1)
        self.gradw = np.einsum("ci,cia->ca", self.w, mesh.grad[self.cells])
        self.mesh = mesh

    def force(self, V1, V0, p1, rho, mu, dt):
        """Force (fx, fy[, fz]) from the end-of-step velocity V1, the previous V0 and pressure p1."""
        m = self.mesh
        c = self.cells
        area = m.area[c]
        cn = m.cells[c]
        u = V1[cn]                                             # (nc, d + 1, d)
        dudt = (V1[cn] - V0[cn]) / dt
        gu = np.einsum("cja,cjb->cab", u, m.grad[c])           # (grad u)_ab = du_a/dx_b
        mass = element_mass(area, cn.shape[1])
        mu_w = np.einsum("ci,cij->cj", self.w, mass)           # int w N_j
        inertia = np.einsum("cj,cja->ca", mu_w, dudt)
        mu_u = np.einsum("cj,cjb->cb", mu_w, u)                # int w u_b
        convect = np.einsum("cb,cab->ca", mu_u, gu)            # int w (u . grad u)_a
        pm = p1[cn].mean(axis=1)
        sigma = mu * (gu + gu.transpose(0, 2, 1))
        for a in range(m.dim):
            sigma[:, a, a] -= pm
        stress = np.einsum("cab,cb->ca", sigma, self.gradw) * area[:, None]
        f = -(rho * (inertia + convect) + stress).sum(axis=0)
        return m.comm.allreduce(f, op=MPI.SUM)


def smooth(signal, width):
    """Centred moving average over `width` samples (edges use the samples available)."""
    if width <= 1:
        return signal
    k = np.ones(width)
    return np.convolve(signal, k, mode="same") / np.convolve(np.ones(len(signal)), k, mode="same")


def statistics(t, cd, cl, t_from, ref_velocity, ref_length, smooth_time=None):
    """Force statistics over t >= t_from: means, maxima, amplitudes ((max - min) / 2), Strouhal.

    The consistent force contains rho du/dt, so step-to-step velocity noise shows in it as
    noise ~ 1/dt.  Maxima and frequency are taken from the signal averaged over smooth_time
    (default 0.05 L_ref / U_ref: far shorter than any shedding period); the raw maxima are
    reported too (cd_max_raw, cl_max_raw).
    """
    t, cd, cl = map(np.asarray, (t, cd, cl))
    sel = t >= t_from
    out = {"window": [float(t_from), float(t[-1]) if len(t) else None], "samples": int(sel.sum())}
    if sel.sum() < 2:
        return out
    t, cd, cl = t[sel], cd[sel], cl[sel]
    if smooth_time is None:
        smooth_time = 0.05 * ref_length / ref_velocity
    dt = (t[-1] - t[0]) / (len(t) - 1)
    w = max(1, int(round(smooth_time / dt)))
    scd, scl = smooth(cd, w), smooth(cl, w)
    out.update(cd_mean=float(cd.mean()), cd_max=float(scd.max()), cd_min=float(scd.min()),
               cd_amplitude=float(0.5 * (scd.max() - scd.min())), cl_mean=float(cl.mean()),
               cl_max=float(scl.max()), cl_min=float(scl.min()),
               cl_amplitude=float(0.5 * (scl.max() - scl.min())),
               cd_max_raw=float(cd.max()), cl_max_raw=float(cl.max()), smooth_time=float(w * dt))
    f = frequency(t, scl)
    out["frequency"] = f
    out["strouhal"] = None if f is None else float(f * ref_length / ref_velocity)
    return out


def frequency(t, signal):
    """Mean frequency from the upward crossings of the mean, with hysteresis (a crossing counts
    only after the signal went below mean - a/4, a the amplitude) so that noise cannot add
    crossings; linear interpolation between samples.  None with fewer than two full periods."""
    s = signal - signal.mean()
    band = 0.25 * 0.5 * (s.max() - s.min())
    armed, tc = False, []
    for i in range(len(s) - 1):
        if s[i] < -band:
            armed = True
        if armed and s[i] < 0 <= s[i + 1]:
            tc.append(t[i] - s[i] * (t[i + 1] - t[i]) / (s[i + 1] - s[i]))
            armed = False
    if len(tc) < 3:
        return None
    return float((len(tc) - 1) / (tc[-1] - tc[0]))
