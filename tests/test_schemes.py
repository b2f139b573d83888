"""The placements of grad p^n (solver.pressure_gradient, see solver.py) on a flow whose
answer is known: plane Poiseuille flow started from its exact profile, run at max CFL about 6.

Both must hold the parabolic profile and the exact pressure gradient: the trapezoidal split (half
of grad p^n at the departure point, half at the arrival nodes) is consistent in a steady state,
like the paper's path integral.
"""
import json
import os

import numpy as np
import pytest

from pfem2mpi.io import read_fields

from conftest import ROOT, mpirun

GEO = """
SetFactory("OpenCASCADE");
Rectangle(1) = {0, 0, 0, 4, 1};
Physical Curve("walls") = {1, 3};
Physical Curve("outlet") = {2};
Physical Curve("inlet") = {4};
Physical Surface("fluid") = {1};
Mesh.MeshSizeMin = 0.1;
Mesh.MeshSizeMax = 0.1;
"""

CASE = """
name = "poiseuille"
[mesh]
file = "channel.geo"
[fluid]
density = 1.0
viscosity = 0.01
[time]
dt = 0.6                  # max CFL about 6 (U_max 1, h about 0.1)
end = 12.0
[initial]
velocity = ["4*y*(1-y)", "0"]
[boundary.inlet]
velocity = ["4*y*(1-y)", "0"]
[boundary.walls]
velocity = [0, 0]
[boundary.outlet]
pressure = 0.0
[solver]
pressure_gradient = "{scheme}"
[output]
progress_every = 1000
"""


@pytest.mark.parametrize("scheme", ["trapezoidal", "path", "blend"])
def test_poiseuille_held_at_large_cfl(tmp_path, scheme):
    (tmp_path / "channel.geo").write_text(GEO)
    (tmp_path / "case.toml").write_text(CASE.replace("{scheme}", scheme))
    r = mpirun(2, [str(tmp_path / "case.toml"), "--out", str(tmp_path / "run"), "--quiet", "--allow-geo"],
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["cfl_max"] > 5.0                  # the large-CFL regime (measured 6.6)
    # the path scheme warns above max CFL 5, once, even with --quiet
    assert r.stderr.count("warning: max CFL") == (1 if scheme == "path" else 0), r.stderr[-2000:]
    f = read_fields(tmp_path / "run")
    x, V, p = f["points"], f["velocity"], f["pressure"].ravel()
    # away from the inlet (where reseeded particles enter) and the outlet (whose natural condition
    # of the symmetric-gradient form is not Poiseuille's)
    mid = (x[:, 0] >= 1.0) & (x[:, 0] <= 3.5)
    err_u = np.abs(V[mid, 0] - 4 * x[mid, 1] * (1 - x[mid, 1])).max()
    err_v = np.abs(V[mid, 1]).max()
    # mu u'' = dp/dx = -8 mu = -0.08
    slope = np.polyfit(x[mid, 0], p[mid], 1)[0]
    print(f"{scheme}: max |u - exact| {err_u:.2e}, max |v| {err_v:.2e}, dp/dx {slope:.5f} (-0.08)")
    assert err_u < 0.02          # measured 0.011 (both)
    assert err_v < 0.02          # measured 0.013
    assert abs(slope + 0.08) < 0.08 * 0.03


def _dfg_2d1(tmp_path, name, *sets):
    r = mpirun(2, [os.path.join(ROOT, "cases", "dfg_2d1.toml"), "--out", str(tmp_path / name), "--quiet",
                   "--set", "fluid.viscosity=0.002", "--set", "time.end=8",
                   "--set", "forces.average_from=7"] + [a for s in sets for a in ("--set", s)],
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads((tmp_path / name / "summary.json").read_text())


@pytest.mark.slow
def test_viscous_force_split_holds_a_steady_flow_at_a_large_viscous_number(tmp_path):
    """DFG 2D-1's mesh at Re 10 (nu 0.002) and dt 0.04: local CFL up to 5 and nu dt / h^2 = 5
    at the cylinder (h = 0.004).  The path integral of K V^n (solver.viscous = "path") grows
    grid waves there (measured: max CFL 5.05 -> 6.6 from t ~ 4, c_D amplitude over [7, 8]
    0.26); the default splits K V^n like grad p^n and stays steady, at the c_D of half the
    step (8.4329 at dt 0.02, where both rules are steady; measured 2026-12-17 with today's
    boundary rules, 8.4407 before them)."""
    big = _dfg_2d1(tmp_path, "dt04", "time.dt=0.04")
    f = big["forces"]["cylinder"]
    print(f"dt 0.04: max CFL {big['cfl_max']:.3f}, c_D {f['cd_mean']:.4f} +- {f['cd_amplitude']:.2e}")
    assert big["cfl_max"] < 5.3                 # measured 5.19 (the first steps)
    assert f["cd_amplitude"] < 0.005            # measured 5.8e-4
    assert f["cl_amplitude"] < 0.005            # measured 2.2e-4
    assert abs(f["cd_mean"] / 8.4329 - 1) < 0.005  # measured 8.4344
