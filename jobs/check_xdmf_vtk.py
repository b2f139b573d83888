"""Open a run's fields.xdmf (and particles.xdmf) with VTK's XDMF reader, the one ParaView's
"XDMF Reader" uses, and print the time steps and arrays it sees.

VTK is not a dependency of pfem2mpi; use any Python with the `vtk` wheel, e.g.
    python3 -m venv /tmp/vtkenv && /tmp/vtkenv/bin/pip install vtk
    /tmp/vtkenv/bin/python jobs/check_xdmf_vtk.py results/dfg_2d2
"""
import os
import sys

from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as S
from vtkmodules.vtkIOXdmf2 import vtkXdmfReader


def show(path):
    r = vtkXdmfReader()
    r.SetFileName(path)
    r.UpdateInformation()
    ts = r.GetOutputInformation(0).Get(S.TIME_STEPS())
    if ts is None:
        sys.exit(f"{path}: VTK found no time steps")
    r.UpdateTimeStep(ts[-1])
    out = r.GetOutputDataObject(0)
    print(f"{path}: {len(ts)} time steps, t = {ts[0]:g} ... {ts[-1]:g}; last: "
          f"{type(out).__name__} with {out.GetNumberOfPoints()} points, {out.GetNumberOfCells()} cells")
    pd = out.GetPointData()
    for i in range(pd.GetNumberOfArrays()):
        a = pd.GetArray(i)
        print(f"  {a.GetName():10s} {a.GetNumberOfComponents()} components, range "
              f"{a.GetRange(-1 if a.GetNumberOfComponents() > 1 else 0)}")


if __name__ == "__main__":
    d = sys.argv[1] if len(sys.argv) > 1 else "results/dfg_2d2"
    for name in ("fields.xdmf", "particles.xdmf"):
        if os.path.exists(os.path.join(d, name)):
            show(os.path.join(d, name))
