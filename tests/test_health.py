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
    parts, step, r = sv.reseeded
    assert parts is s.parts and step == s.step == 1 and r.stray is None
    assert sv.health(s, 100.0)[0] is None
    # the step's audit is what health reads: a stray particle in it is reported
    sv.reseeded = (s.parts, s.step, r._replace(stray=(1234, np.array([0.5, 0.25]), 0)))
    problem = sv.health(s, 100.0)[0]
    assert problem.startswith("particle 1234 at (0.5, 0.25) is outside its cell")
    counts = r.counts.copy()
    counts[3, 1] = 0
    sv.reseeded = (s.parts, s.step, r._replace(counts=counts))
    problem = sv.health(s, 100.0)[0]
    assert "sub-element 1 of mesh cell" in problem and "holds 0 particle(s)" in problem
    sv.reseeded = (s.parts, s.step, r)


def test_health_audits_a_set_it_has_no_audit_for(stepped):
    sv, s = stepped
    keep = sv.reseeded
    x0 = s.parts.x[7].copy()
    try:
        s.parts.x[7] += 5.0                       # far outside its cell
        sv.reseeded = (P.Particles(dim=2), s.step, keep[2])   # an audit of another set
        problem = sv.health(s, 100.0)[0]
        assert problem.startswith(f"particle {int(s.parts.pid[7])} at ") and "outside its cell" in problem
        sv.reseeded = None
        assert "outside its cell" in sv.health(s, 100.0)[0]
    finally:
        s.parts.x[7] = x0
        sv.reseeded = keep
    assert sv.health(s, 100.0)[0] is None
