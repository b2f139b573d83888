"""The acceleration at velocity-boundary nodes (boundary_accel.py), by hand, in 2D and 3D.

V_D = (1 + x + t r, 0[, 0]) on the whole boundary of the unit square / cube: it crosses the
sides x = 0 and x = 1 along their normal (chi = 1: the interior's acceleration) and is tangent
to the others (chi = 0: dV_D/dt + (V_D . grad_s) V_D = (r + 1 + x + r dt / 2) e_x from the
data, V_D taken at t^{n+1/2}).
"""
from types import SimpleNamespace

import numpy as np
import pytest

from pfem2mpi.boundary_accel import BoundaryAcceleration
from conftest import local_meshes

from test_particles import cube_mesh


@pytest.fixture(scope="module")
def meshes(cavity_gm):
    m2 = local_meshes(cavity_gm, 1)[0]
    c = cube_mesh(4)
    m3 = SimpleNamespace(**vars(c), area=c.vol, dim=3)
    return {2: m2, 3: m3}


@pytest.mark.parametrize("d", [2, 3])
def test_boundary_acceleration_by_hand(meshes, d):
    m = meshes[d]
    x = m.points
    on = np.isclose(x, 0.0) | np.isclose(x, 1.0)
    vel = np.flatnonzero(on.any(axis=1))
    bc = SimpleNamespace(vel_nodes=vel)
    r = np.array([0.5, 0.0, 0.0][:d])
    dt = 0.1
    VD0 = np.zeros((len(vel), d))
    VD0[:, 0] = 1.0 + x[vel, 0]
    VD1 = VD0 + dt * r
    a_int = np.tile(np.array([3.0, -1.0, 2.0][:d]), (len(x), 1))
    a_int[vel] = np.nan                          # never read at velocity nodes
    ba = BoundaryAcceleration(m, bc, "extrapolated")
    a = ba(a_int, VD0, VD1, dt)
    side = on[vel, 0] & ~on[vel, 1:].any(axis=1)       # on x = 0 or 1 only: crossed
    tangent = ~on[vel, 0]                              # on the other sides only
    assert side.sum() > 4 and tangent.sum() > 4
    assert np.abs(a[side] - [3.0, -1.0, 2.0][:d]).max() < 1e-12
    expect = np.zeros((tangent.sum(), d))
    expect[:, 0] = 1.0 + x[vel[tangent], 0] + 0.5 * dt * r[0]
    assert np.abs(a[tangent] - (r + expect)).max() < 1e-12
    # chi: 1 on the crossed sides, 0 where V_D is tangent to a facet (also where the sides meet)
    chi = ba.crossing(0.5 * (VD0 + VD1))
    assert np.abs(chi[side] - 1.0).max() < 1e-12 and np.abs(chi[~side]).max() < 1e-12
    # the other rule: dV_D/dt everywhere; a wall at rest (V_D = 0) gets 0 with either
    assert np.abs(BoundaryAcceleration(m, bc, "time_derivative")(a_int, VD0, VD1, dt) - r).max() < 1e-14
    assert np.abs(ba(a_int, 0 * VD0, 0 * VD0, dt)).max() == 0.0
