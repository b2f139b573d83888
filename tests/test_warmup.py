"""The warm-up compiles every kernel signature a run uses: after _warmup.run(2) and run(3), a 2D
and a 3D run on two ranks (with migration, reseeding, nodes traced back from an inlet, output, a
checkpoint and a restart from it) compile nothing more.  A kernel compiled inside a run would be
compiled by every rank at once (numba's on-disk cache written concurrently) and inside the
timings; the kernels are typed by the dtypes and layouts of their arrays, so a field or mesh
array whose dtype changes must change in the warm-up too."""
import json
import os

import pytest

from conftest import ROOT, mpirun

SCRIPT = """
import importlib, json, pkgutil, sys
from mpi4py import MPI
import pfem2mpi
from pfem2mpi import _warmup, run
from pfem2mpi.config import load_case

comm = MPI.COMM_WORLD
kernels = {}
for info in pkgutil.iter_modules(pfem2mpi.__path__):
    if info.name == "__main__":
        continue
    mod = importlib.import_module("pfem2mpi." + info.name)
    for name, f in vars(mod).items():
        if hasattr(f, "signatures") and hasattr(f, "py_func"):
            kernels[f"{info.name}.{name}"] = f
run.warmup(comm, 2)
run.warmup(comm, 3)
before = {k: len(f.signatures) for k, f in kernels.items()}
out = sys.argv[1]
for name, sets in (("dfg_2d2", ["mesh.params={size = 0.05, cylinder_size = 0.02, wake_size = 0.05}",
                                "time.dt=0.02"]),
                   ("dfg_3d1z", ["mesh.params={size = 0.1, cylinder_size = 0.04, wake_size = 0.06}",
                                 "time.dt=0.05"])):
    case = load_case(f"{sys.argv[2]}/cases/{name}.toml", sets + ["output.every=2"])
    run.run(comm, case, f"{out}/{name}", max_steps=3, quiet=True)
    run.run(comm, case, f"{out}/{name}", max_steps=5, quiet=True, restart="latest")
new = {k: [str(s) for s in f.signatures[before[k]:]] for k, f in kernels.items()
       if len(f.signatures) > before[k]}
print("RANK", comm.rank, len(kernels), json.dumps(new))
"""


@pytest.mark.mpi
def test_runs_compile_nothing_after_the_warmup(tmp_path):
    script = tmp_path / "sig.py"
    script.write_text(SCRIPT)
    r = mpirun(2, [str(tmp_path / "runs"), ROOT], timeout=600, script=script,
               env={"PFEM2MPI_CACHE": str(tmp_path / "cache")})
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [ln.split(" ", 3) for ln in r.stdout.splitlines() if ln.startswith("RANK ")]
    assert sorted(int(ln[1]) for ln in lines) == [0, 1]
    for _, rank, count, new in lines:
        assert int(count) >= 40                 # the kernels of every module were found
        assert json.loads(new) == {}, (rank, new)
    assert os.path.exists(tmp_path / "runs" / "dfg_3d1z" / "summary.json")
