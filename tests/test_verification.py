"""Exact Navier-Stokes solutions (jobs/verify.py) with the exact velocity on the whole boundary,
which the fluid both enters and leaves: the errors and orders reached.

Measured (2 ranks, dt = 2 h / U_max, max CFL 2.4-2.6, the defaults: "blend" with the viscous
force split like grad p^n), relative L2 velocity error: Kovasznay h = 0.1: 1.56e-2, h = 0.05:
4.34e-3 (order 1.85), h = 0.025: 1.45e-3 (1.58); the rms error within four cells of the
boundary 2.7-3.1 times the rest (with the viscous path integral, before 2026-12-17: 1.56e-2,
4.25e-3, 1.60e-3; with "trapezoidal": 2.36e-2, 7.04e-3, 2.27e-3).  Before velocity-boundary
nodes took their known increment (solver.py, stage III): 2.73e-2, 3.18e-2, 2.46e-3, with
single nodes next to the boundary off by 0.77.
"""
import os
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "jobs"))
import verify  # noqa: E402


@pytest.fixture(scope="module")
def kovasznay(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("verify"))
    env = {"PFEM2MPI_CACHE": os.path.join(out, "cache")}
    return {h: verify.run_one("kovasznay", h, 2.0, 2, out, [], env) for h in (0.1, 0.05)}


@pytest.mark.mpi
def test_kovasznay_errors_and_order(kovasznay):
    a, b = kovasznay[0.1], kovasznay[0.05]
    assert 2.0 < b["cfl_max"] < 3.0
    assert a["l2"] < 0.017 and b["l2"] < 0.0047            # measured 0.0156, 0.00434
    order = verify.math.log(a["l2"] / b["l2"]) / verify.math.log(2.0)
    assert order > 1.8                                       # measured 1.85
    assert b["max"] < 0.055                                  # measured 0.050 (was 0.77)


@pytest.mark.mpi
def test_kovasznay_error_next_to_the_boundary_is_of_the_interior_order(kovasznay):
    b = kovasznay[0.05]
    assert b["rms_boundary"] < 3.0 * b["rms_interior"]       # measured 2.90 (was 6.1)


@pytest.mark.mpi
@pytest.mark.slow
def test_kovasznay_at_max_cfl_10_with_a_large_viscous_number(tmp_path):
    """h = 0.0125, max CFL 10.5, nu dt / h^2 = 6.2: the viscous force split like grad p^n keeps
    the error within 7 times that at max CFL 1.3 (2.88e-4); the paper's path integral of
    K V^n (solver.viscous = "path") gave 1.13e-2 here, 39 times."""
    r = verify.run_one("kovasznay", 0.0125, 8.0, 2, str(tmp_path), [],
                       {"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert 10.0 < r["cfl_max"] < 11.0                        # measured 10.48
    assert r["l2"] < 2.5e-3                                  # measured 2.04e-3


@pytest.mark.mpi
def test_taylor_green_vortex_carried_through_the_boundary(tmp_path):
    r = verify.run_one("taylor_green", 0.05, 2.0, 2, str(tmp_path), [],
                       {"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert 2.0 < r["cfl_max"] < 2.6
    assert r["l2"] < 0.035                                   # measured 0.0332
    assert r["rms_boundary"] < 3.0 * r["rms_interior"]       # measured 0.68
