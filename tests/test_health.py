"""Solver.health's particle checks: the reseeding's audit of the step is used, a stray particle
and an under-filled sub-element are reported with where they are, and without a current audit
(another particle set, another step) health audits the set itself."""
import os

import numpy as np
import pytest
from mpi4py import MPI

from pfem2mpi import config, particles as P, solver as SV
from pfem2mpi.mesh import load_mesh

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def stepped():
    case = config.load_case(os.path.join(ROOT, "cases", "cavity_re100.toml"),
                            ["mesh.params.size=0.1", "mesh.params.wall_size=0.1"])
    mesh = load_mesh(MPI.COMM_WORLD, case)
    sv = SV.Solver(mesh, case)
    s = sv.initial_state()
    sv.step(s)
    return sv, s


def test_health_uses_the_reseeding_audit(stepped):
    sv, s = stepped
    parts, step, stray, least = keep = sv.reseeded
    assert parts is s.parts and step == s.step == 1 and stray is None
    # what the step keeps of its audit is the emptiest sub-element (count, cell, sub-element)
    _, counts = P.audit(s.parts.x, s.parts.cell, sv.mesh.bary, sv.mesh.n_own_cells, 1e-9)
    assert least == SV.fewest(counts) and least[0] == counts.min() >= 1
    assert counts[least[1], least[2]] == least[0]
    assert SV.fewest(np.array([[3, 2, 5], [1, 4, 1]])) == (1, 1, 0)
    assert sv.health(s, 100.0)[0] is None
    # the step's audit is what health reads: a stray particle in it is reported
    sv.reseeded = (s.parts, s.step, (1234, np.array([0.5, 0.25]), 0), least)
    problem = sv.health(s, 100.0)[0]
    assert problem.startswith("particle 1234 at (0.5, 0.25) is outside its cell")
    sv.reseeded = (s.parts, s.step, None, (0, 3, 1))
    problem = sv.health(s, 100.0)[0]
    assert "sub-element 1 of mesh cell" in problem and "holds 0 particle(s)" in problem
    sv.reseeded = keep


def test_health_audits_a_set_it_has_no_audit_for(stepped):
    sv, s = stepped
    keep = sv.reseeded
    x0 = s.parts.x[7].copy()
    try:
        s.parts.x[7] += 5.0                       # far outside its cell
        sv.reseeded = (P.Particles(dim=2), s.step, None, keep[3])   # an audit of another set
        problem = sv.health(s, 100.0)[0]
        assert problem.startswith(f"particle {int(s.parts.pid[7])} at ") and "outside its cell" in problem
        sv.reseeded = None
        assert "outside its cell" in sv.health(s, 100.0)[0]
    finally:
        s.parts.x[7] = x0
        sv.reseeded = keep
    assert sv.health(s, 100.0)[0] is None
