"""The same case on 1, 2 and 3 ranks (3 oversubscribed on a 2-core machine) agrees over 20 steps.

Tolerance: fields and forces agree to 1e-10 relative (measured: about 1e-15, the round-off of
parallel sums); the particle balance (seeded, outflow, deleted, alive) agrees exactly.
"""
import json
import os

import numpy as np
import pytest

from pfem2mpi.io import read_forces

from conftest import ROOT, mpirun

COARSE = ["--set", "mesh.params.size=0.04", "--set", "mesh.params.cylinder_size=0.01",
          "--set", "mesh.params.wake_size=0.02", "--steps", "20", "--quiet"]
CASES = {"dfg_2d1": [], "dfg_2d2": ["--set", "time.dt=0.01"]}   # dt 0.01: max CFL about 2 at 2D-2


@pytest.fixture(scope="module", params=sorted(CASES))
def runs(request, tmp_path_factory):
    name = request.param
    base = tmp_path_factory.mktemp(name)
    env = {"PFEM2MPI_CACHE": str(base / "cache")}
    out = {}
    for n in (1, 2, 3):
        d = base / f"n{n}"
        r = mpirun(n, [os.path.join(ROOT, "cases", f"{name}.toml"), "--out", str(d)]
                   + COARSE + CASES[name], env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        out[n] = {"fields": dict(np.load(d / "fields.npz")),
                  "summary": json.loads((d / "summary.json").read_text()),
                  "forces": read_forces(d / "forces_cylinder.csv")}
    return out


@pytest.mark.mpi
@pytest.mark.parametrize("n", [2, 3])
def test_fields_agree_across_rank_counts(runs, n):
    a, b = runs[1]["fields"], runs[n]["fields"]
    assert a["step"] == b["step"] == 20
    for k in ("velocity", "pressure"):
        scale = np.abs(a[k]).max()
        assert np.abs(a[k] - b[k]).max() <= 1e-10 * scale, k


@pytest.mark.mpi
@pytest.mark.parametrize("n", [2, 3])
def test_forces_agree_across_rank_counts(runs, n):
    a, b = runs[1]["forces"], runs[n]["forces"]
    assert len(a["cd"]) == len(b["cd"]) == 20
    for k in ("cd", "cl"):
        x, y = np.array(a[k]), np.array(b[k])
        assert np.abs(x - y).max() <= 1e-10 * np.abs(x).max(), k


@pytest.mark.mpi
@pytest.mark.parametrize("n", [1, 2, 3])
def test_particle_balance_exact(runs, n):
    bal = runs[n]["summary"]["particle_balance"]
    assert bal["seeded"] - bal["outflow"] - bal["deleted"] == bal["alive"]
    assert bal == runs[1]["summary"]["particle_balance"]
    assert bal["outflow"] > 0
    if n > 1:   # particles really crossed between ranks
        assert runs[n]["summary"]["migration"]["sent"] > 0
