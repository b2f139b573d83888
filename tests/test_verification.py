"""Exact Navier-Stokes solutions (jobs/verify.py) with the exact velocity on the whole boundary,
which the fluid both enters and leaves: the errors and orders reached.

Measured (2 ranks, dt = 2 h / U_max, max CFL 2.4-2.6, the defaults), relative L2 velocity
error: Kovasznay h = 0.1: 7.29e-3, h = 0.05: 1.73e-3 (order 2.08); the rms error within four
cells of the boundary 1.4-2.6 times the rest.  Before velocity-boundary nodes took the material
acceleration (boundary_accel.py; solver.boundary_acceleration = "time_derivative"): 1.56e-2,
4.34e-3 (order 1.85), 2.7-3.1 times.  Before they took their known increment (solver.py, stage
III): 2.73e-2, 3.18e-2, with single nodes next to the boundary off by 0.77.
"""
import json
import os
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "jobs"))
import verify  # noqa: E402


def _at_cfl_2(tmp_path_factory, name, hs):
    """{h: row} of solution `name` at dt = 2 h / U_max on 2 ranks."""
    out = str(tmp_path_factory.mktemp(name))
    env = {"PFEM2MPI_CACHE": os.path.join(out, "cache")}
    return {h: verify.run_one(name, h, 2.0, 2, out, [], env) for h in hs}


@pytest.fixture(scope="module")
def kovasznay(tmp_path_factory):
    return _at_cfl_2(tmp_path_factory, "kovasznay", (0.1, 0.05))


@pytest.mark.mpi
def test_kovasznay_errors_and_order(kovasznay):
    a, b = kovasznay[0.1], kovasznay[0.05]
    assert 2.0 < b["cfl_max"] < 3.0
    assert a["l2"] < 0.008 and b["l2"] < 0.0019             # measured 0.00729, 0.00173
    order = verify.math.log(a["l2"] / b["l2"]) / verify.math.log(2.0)
    assert order > 1.95                                      # measured 2.08
    assert b["max"] < 0.016                                  # measured 0.0151 (was 0.77)


@pytest.mark.mpi
def test_kovasznay_error_next_to_the_boundary_is_of_the_interior_order(kovasznay):
    b = kovasznay[0.05]
    assert b["rms_boundary"] < 3.0 * b["rms_interior"]       # measured 2.62 (was 6.1)


@pytest.mark.mpi
@pytest.mark.slow
def test_kovasznay_at_max_cfl_10_with_a_large_viscous_number(tmp_path):
    """h = 0.0125, max CFL 10.5, nu dt / h^2 = 6.2: 2.95e-4, 2.3 times the error at max CFL 1.3
    (1.28e-4).  With the empty nodes taking the trapezoidal halves at the node: 1.59e-3; with
    the boundary rule "time_derivative" too: 2.04e-3; the paper's path integral of K V^n
    (solver.viscous = "path") before that: 1.13e-2."""
    r = verify.run_one("kovasznay", 0.0125, 8.0, 2, str(tmp_path), [],
                       {"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert 10.0 < r["cfl_max"] < 11.0                        # measured 10.47
    assert r["l2"] < 3.3e-4                                  # measured 2.95e-4


@pytest.fixture(scope="module")
def taylor_green(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("verify_tg"))
    env = {"PFEM2MPI_CACHE": os.path.join(out, "cache")}
    return {(h, c): verify.run_one("taylor_green", h, c, 2, out, [], env)
            for h, c in ((0.1, 2.0), (0.05, 2.0), (0.05, 1.0), (0.05, 0.5))}


@pytest.mark.mpi
def test_taylor_green_vortex_carried_through_the_boundary(taylor_green):
    """h = 0.05 at max CFL 1.2 and 0.6 (measured 8.71e-3, 4.57e-3 with the defaults of
    2026-12-22; 9.20e-3, 4.74e-3 with streamline_extrapolation 0.5 and halves_extrapolation 0;
    with the viscous force of before, solver.viscous_time = "first_order": 2.07e-2, 9.84e-3)."""
    r1, r2 = taylor_green[0.05, 1.0], taylor_green[0.05, 0.5]
    assert 1.0 < r1["cfl_max"] < 1.3 and 0.5 < r2["cfl_max"] < 0.65
    assert r1["l2"] < 0.0097 and r2["l2"] < 0.005            # measured 0.00871, 0.00457
    assert r1["rms_boundary"] < 3.0 * r1["rms_interior"]     # measured 0.86


@pytest.mark.mpi
def test_taylor_green_orders_in_space_and_time_on_coarse_meshes(taylor_green):
    """At max CFL 2.3 from h = 0.1 to 0.05: order 1.92 (first_order viscous time: 1.37).  On
    h = 0.05 against dt (max CFL 2.3 / 1.2 / 0.6): the error's change from one dt to the next
    falls by 3.9 as dt halves, time order 1.98 over a spatial floor of about 3e-3 (first_order:
    2.2, i.e. order 1.1).  The default streamline_extrapolation 0.55 is first order in time
    with a small constant: it shows on finer meshes (README: h = 0.0125, order 1.77 from
    0.025), not on these."""
    import math
    a, b = taylor_green[0.1, 2.0], taylor_green[0.05, 2.0]
    assert math.log(a["l2"] / b["l2"]) / math.log(2.0) > 1.85    # measured 1.92
    e2, e1, e05 = (taylor_green[0.05, c]["l2"] for c in (2.0, 1.0, 0.5))
    assert math.log((e2 - e1) / (e1 - e05)) / math.log(2.0) > 1.7  # measured 1.98


@pytest.mark.mpi
def test_flow_through_velocity_boundaries_agrees_across_rank_counts(tmp_path):
    """Kovasznay flow on h = 0.05 at max CFL about 5 for 20 steps on 1, 2 and 3 ranks: every
    boundary rule of 2026-12-17 is active (the extrapolated acceleration where the flow crosses
    the sides, the data's along the top and bottom, nodes no particle reaches traced back to
    where the fluid entered, particles held where it leaves, the trapezoidal halves of the
    blend), and the fields agree to round-off (the rank-agreement tests of test_mpi.py use
    DFG, whose only crossed velocity boundary is the inlet)."""
    runs = _on_1_2_3_ranks(tmp_path, "kovasznay", 0.05, 20)
    sa = runs[1][1]
    assert 4.5 < sa["cfl_max"] < 5.5                     # measured 4.93
    assert sa["empty_node_projections"] > 100            # the band at the inflow: measured 1660


def _on_1_2_3_ranks(tmp_path, name, h, steps):
    """`steps` steps of solution `name` on mesh size h at dt = 4 h / U_max on 1, 2 and 3 ranks:
    {ranks: (fields, summary)}, after checking that the fields agree to round-off (measured
    1e-15 and 3e-14 for velocity and pressure) and the particles and empty nodes are the same."""
    import numpy as np
    from conftest import mpirun
    from pfem2mpi.io import read_fields
    sol = verify.SOLUTIONS[name]
    case = tmp_path / f"{name}.toml"
    case.write_text(verify.case_text(sol, h, 4.0 * h / sol["umax"]))
    env = {"PFEM2MPI_CACHE": str(tmp_path / "cache")}
    runs = {}
    for n in (1, 2, 3):
        d = tmp_path / f"n{n}"
        r = mpirun(n, [str(case), "--out", str(d), "--steps", str(steps), "--quiet"], env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        runs[n] = (read_fields(d), json.loads((d / "summary.json").read_text()))
    a, sa = runs[1]
    assert a["step"] == steps
    for n in (2, 3):
        b, sb = runs[n]
        for k in ("velocity", "pressure"):
            assert np.abs(a[k] - b[k]).max() <= 1e-10 * np.abs(a[k]).max(), (n, k)
        assert sb["particles"] == sa["particles"]
        assert sb["empty_node_projections"] == sa["empty_node_projections"]
    return runs


@pytest.fixture(scope="module")
def ethier_steinman(tmp_path_factory):
    return _at_cfl_2(tmp_path_factory, "ethier_steinman", (0.25, 0.125))


@pytest.mark.mpi
def test_ethier_steinman_3d_errors_and_order(ethier_steinman):
    """The 3D exact solution (a Beltrami flow through every face of [-1, 1]^3, to t = 2) on
    tetrahedra, max CFL 2.4-2.6: relative L2 2.17e-2 / 5.55e-3 at h = 0.25 / 0.125, order
    1.97 (1.95 on to h = 0.0625, 1.43e-3: README, Verification); the rms error within four
    cells of the boundary 0.97 times the rest."""
    import math
    a, b = ethier_steinman[0.25], ethier_steinman[0.125]
    assert 2.3 < a["cfl_max"] < 2.5 and 2.5 < b["cfl_max"] < 2.7   # measured 2.36, 2.62
    assert a["l2"] < 0.023 and b["l2"] < 0.0059                    # measured 0.02173, 0.00555
    assert math.log(a["l2"] / b["l2"]) / math.log(2.0) > 1.85      # measured 1.97
    assert b["rms_boundary"] < 1.5 * b["rms_interior"]             # measured 0.97


@pytest.mark.mpi
def test_3d_flow_through_velocity_boundaries_agrees_across_rank_counts(tmp_path):
    """Ethier-Steinman on h = 0.25 at max CFL about 5 for 6 steps on 1, 2 and 3 ranks: every
    face is a velocity boundary the fluid enters and leaves, and the fields agree to round-off.
    The nodes next to the inflow that no particle reaches are traced back across the
    partition (backtrack.py): before, a path that left the rank's cells kept the fallback
    dt a^n and the 2-rank fields differed from the 1-rank ones by up to 0.6 (1 path of 199
    in the first step; measured now: 2 / 9 paths handed on, none lost)."""
    runs = _on_1_2_3_ranks(tmp_path, "ethier_steinman", 0.25, 6)
    sa = runs[1][1]
    assert 4.3 < sa["cfl_max"] < 5.3 and sa["empty_node_projections"] > 10   # 4.5, 1053
    assert sa["empty_node_paths_handed_on"] == 0
    for n in (2, 3):
        sb = runs[n][1]
        assert sb["empty_node_paths_handed_on"] > 0 and sb["empty_node_backtracks_failed"] == 0
