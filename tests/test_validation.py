"""Validation against published numbers (data in tests/data, copied from the project's shared
reference data with their sources):

- lid-driven cavity, Re = 100 and 1000: centre-line velocities against Ghia, Ghia & Shin (1982);
- DFG 2D-1 (Schafer & Turek 1996): drag coefficient within 1% of 5.57953523384;
- DFG 2D-2 (Schafer & Turek 1996), the default case as shipped: c_D max, c_L max and St inside
  the published intervals.
"""
import csv
import json
import os

import numpy as np
import pytest

from pfem2mpi.io import probe, read_fields

from conftest import DATA, ROOT, mpirun


def ghia(re):
    rows = [r for r in csv.DictReader(open(os.path.join(DATA, "ghia1982.csv"))) if r["Re"] == str(re)]
    u = np.array([(float(r["coordinate"]), float(r["value"])) for r in rows if r["line"] == "u_vertical"])
    v = np.array([(float(r["coordinate"]), float(r["value"])) for r in rows if r["line"] == "v_horizontal"])
    return u, v


def centreline_deviation(out_dir, re):
    f = read_fields(out_dir)
    u, v = ghia(re)
    pu, _ = probe(f, np.stack([np.full(len(u), 0.5), u[:, 0]], 1))
    pv, _ = probe(f, np.stack([v[:, 0], np.full(len(v), 0.5)], 1))
    return np.abs(pu[:, 0] - u[:, 1]).max(), np.abs(pv[:, 1] - v[:, 1]).max()


# measured (2 ranks): Re 100: 0.0053 / 0.0092; Re 1000: 0.0041 / 0.0171 at the case's dt 0.01
# (max CFL 3.4), 0.0043 / 0.0174 at dt 0.02 (max CFL 6.7), 0.0045 / 0.0189 at dt 0.04 (max CFL
# 13.4; 2026-12-21), which the test runs: a quarter of the steps of what was the suite's slowest
# test (231 s on a slow hour), to t = 40 as the case (t = 30 is not yet steady: 0.0047 / 0.0145
# at dt 0.02) (max |u|, |v| deviation from Ghia)
@pytest.mark.slow
@pytest.mark.parametrize("re, u_tol, v_tol, extra", [(100, 0.008, 0.012, []),
                                                     (1000, 0.008, 0.022, ["--set", "time.dt=0.04"])])
def test_cavity_against_ghia(tmp_path, re, u_tol, v_tol, extra):
    r = mpirun(2, [os.path.join(ROOT, "cases", f"cavity_re{re}.toml"), "--out", str(tmp_path), "--quiet"]
               + extra, env={"PFEM2MPI_CACHE": str(tmp_path / "cache")}, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    du, dv = centreline_deviation(tmp_path, re)
    s = json.loads((tmp_path / "summary.json").read_text())
    print(f"cavity Re {re}: max |u - Ghia| = {du:.4f}, max |v - Ghia| = {dv:.4f}, max CFL {s['cfl_max']:.2f}")
    assert du < u_tol
    assert dv < v_tol
    assert s["cfl_max"] > 2.0


@pytest.mark.slow
def test_dfg_2d1_drag_within_one_percent(tmp_path):
    r = mpirun(2, [os.path.join(ROOT, "cases", "dfg_2d1.toml"), "--out", str(tmp_path), "--quiet"],
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    ref = json.load(open(os.path.join(DATA, "schafer_turek_2d1_2d2.json")))["2D-1_reference"]
    cd = s["forces"]["cylinder"]["cd_mean"]
    print(f"DFG 2D-1: cd = {cd:.5f} (reference {ref['c_D']}), max CFL {s['cfl_max']:.2f}")
    assert abs(cd - ref["c_D"]) / ref["c_D"] < 0.01
    assert s["cfl_max"] > 1.0   # large steps, not an explicit-scheme time step


@pytest.mark.slow
def test_dfg_2d2_inside_the_published_intervals(tmp_path):
    """The default case (23,780 triangles, dt 0.005, max CFL 3.9) to t = 10, statistics over
    [7, 10], without its field outputs and periodic checkpoints (the one at the end stays).
    Measured 2026-12-22 (2 ranks, the defaults halves_extrapolation = 0.5,
    streamline_extrapolation = 0.55): 3.2226 / 1.0074 / 0.3043, c_D max and c_L max 0.0026
    inside their bounds (the run is the same on any rank count, so the margin is not noise: a
    change of the scheme that moves them shows here); with the defaults of before (0, 0.5) the
    lift's peak was outside, 1.0290."""
    r = mpirun(2, [os.path.join(ROOT, "cases", "dfg_2d2.toml"), "--out", str(tmp_path), "--quiet",
                   "--set", "output.every=100000", "--set", "checkpoint.every=100000"],
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")}, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    f = s["forces"]["cylinder"]
    ref = json.load(open(os.path.join(DATA, "schafer_turek_2d1_2d2.json")))["2D-2"]
    assert f["strouhal"] is not None, f          # shedding found in the window
    print(f"DFG 2D-2: c_D max {f['cd_max']:.4f}, c_L max {f['cl_max']:.4f}, St {f['strouhal']:.4f}, "
          f"max CFL {s['cfl_max']:.2f}")
    assert ref["c_D_max"][0] <= f["cd_max"] <= ref["c_D_max"][1]
    assert ref["c_L_max"][0] <= f["cl_max"] <= ref["c_L_max"][1]
    assert ref["St"][0] <= f["strouhal"] <= ref["St"][1]
    assert s["cfl_max"] > 3.5            # the large-step regime: icoFoam needs Courant 1 here
