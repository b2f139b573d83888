"""Case files: defaults, overrides, and clear errors for bad keys and values."""
import os
import re

import numpy as np
import pytest

from pfem2mpi.config import CaseError, load_case, to_toml
from pfem2mpi.expr import evaluate

CASES = os.path.join(os.path.dirname(os.path.dirname(__file__)), "cases")


def write(tmp_path, text):
    p = tmp_path / "case.toml"
    p.write_text(text)
    return str(p)


BASE = """
[mesh]
generator = "cavity"
[fluid]
density = 1.0
viscosity = 0.01
[time]
dt = 0.1
end = 1.0
[boundary.lid]
velocity = [1, 0]
[boundary.walls]
velocity = [0, 0]
"""


def test_shipped_cases_load():
    for name in sorted(os.listdir(CASES)):
        if name.endswith(".toml"):
            case = load_case(os.path.join(CASES, name))
            assert case["time"]["dt"] > 0


def test_override_and_defaults(tmp_path):
    case = load_case(write(tmp_path, BASE), ["time.dt=0.005", "particles.max_per_subelement=2",
                                             "boundary.lid.velocity=['sin(t)', 0]"])
    assert case["time"]["dt"] == 0.005
    assert case["particles"]["max_per_subelement"] == 2
    assert case["particles"]["min_per_subelement"] == 1
    assert case["boundary"]["lid"]["velocity"] == ["sin(t)", 0]
    # the resolved case round-trips through TOML
    again = load_case(write(tmp_path, to_toml(case)))
    assert again["time"] == case["time"] and again["boundary"] == case["boundary"]


@pytest.mark.parametrize("override, message", [
    (["time.dtt=1"], "time.dtt"),
    (["solverr.x=1"], "solverr"),
    (["fluid.viscosity=-1"], "fluid.viscosity"),
    (["fluid.density=0"], "fluid.density"),
    (["time.dt=0"], "time.dt"),
    (["time.dt='fast'"], "time.dt"),
    (["particles.min_per_subelement=3", "particles.max_per_subelement=2"], "min"),
    (["particles.max_per_subelement=0"], "per sub-element"),
    (["particles.max_substeps=40000"],
     "particles.max_substeps = 40000: must be between 1 and 32767"),
    (["boundary.lid.velocity=['2*q', 0]"], "unknown name"),
    (["boundary.lid.velocity=['2*(x', 0]"], "does not parse"),
    (["boundary.lid.speed=1"], "speed"),
    (["forces.boundaries=['cylinder']"], "cylinder"),
    (["solver.pressure_gradient='midpoint'"], "pressure_gradient"),
    (["solver.pressure_offcentring=0.7"], "pressure_offcentring"),
    (["solver.viscous='both'"], "solver.viscous = 'both': expected 'with_pressure', 'path' or 'mesh'"),
    (["solver.boundary_acceleration='exact'"],
     "solver.boundary_acceleration = 'exact': expected 'extrapolated' or 'time_derivative'"),
    (["solver.viscous_time='second'"],
     "solver.viscous_time = 'second': expected 'centred' or 'first_order'"),
    (["solver.blend_cfl=[4.0, 2.0]"], "solver.blend_cfl = [4.0, 2.0]: expected two CFL numbers"),
    (["initial.pressure='x.real'"], "initial.pressure = 'x.real': 'x.real' (Attribute)"),
    (["initial.pressure=true"], "initial.pressure = True: expected a number or an expression"),
    (["mesh.max_cells=0"], "mesh.max_cells = 0: must be positive"),
    (["boundary.lid.velocity=[1, 0, 0, 0]"], "boundary.lid.velocity = [1, 0, 0, 0]: expected [vx, vy] (2D) or [vx, vy, vz] (3D)"),
    (["boundary.lid.velocity=[1, 0, 0]"], "boundary.walls.velocity has 2 components but boundary.lid.velocity has 3"),
    (["initial.velocity=[0, 0, 0]"], "boundary.lid.velocity has 2 components but initial.velocity has 3"),
    (["forces.pressure_points=[[0.1, 'a']]"], "forces.pressure_points[0] = [0.1, 'a']: expected [x, y] or [x, y, z] (numbers)"),
    (["forces.reference_area=0"], "forces.reference_area = 0.0: must be positive"),
    # non-finite numbers (TOML's inf, and 1e400, which reads as inf): refused before any run
    (["time.end=inf"], "time.end = inf: expected a finite number"),
    (["time.dt=inf"], "time.dt = inf: expected a finite number"),
    (["fluid.density=1e400"], "fluid.density = inf: expected a finite number"),
    (["fluid.viscosity=-inf"], "fluid.viscosity = -inf: expected a finite number"),
    (["time.max_steps=-1"], "time.max_steps = -1: must be >= 0"),
    (["mesh.size_factor=0"], "mesh.size_factor = 0.0: must be positive"),
    (["solver.streamline_extrapolation=1.5"], "solver.streamline_extrapolation = 1.5: must be in [0, 1]"),
    (["output.progress_every=0"], "output.progress_every = 0: must be >= 1"),
    (["solver.halves_extrapolation=-0.5"], "solver.halves_extrapolation = -0.5: must be in [0, 1]"),
    (["solver.blend_cfl=[2, inf]"], "solver.blend_cfl = [2, inf]: expected two CFL numbers"),
    (["forces.pressure_points=[[0.1, nan]]"], "forces.pressure_points[0] = [0.1, nan]: expected"),
    (["particles.projection='cubic'"], "particles.projection = 'cubic': expected 'linear' or 'mean'"),
    (["name=5"], "name = 5: expected a short name"),
    (["name='../../escaped'"], "name = '../../escaped': expected a short name"),
    (['name="a\\nb"'], "name = 'a\\nb': expected a short name"),   # a newline
    (["reference.cd_mean=0"], "reference.cd_mean = 0: expected a non-zero number or an interval"),
    (["reference.cd_mean=[1]"], "reference.cd_mean = [1]: expected"),
    (["reference.cd_mean=['a', 'b']"], "reference.cd_mean = ['a', 'b']: expected"),
    (["reference.cd_mean=[2, 1]"], "reference.cd_mean = [2, 1]: expected"),
    (["boundary.lid.pressure=0"], "boundary.lid: gives both 'velocity' and 'pressure'"),
])
def test_bad_values_name_the_problem(tmp_path, override, message):
    with pytest.raises(CaseError, match=re.escape(message)):
        load_case(write(tmp_path, BASE), override)


def test_good_reference_values_pass(tmp_path):
    case = load_case(write(tmp_path, BASE), ["reference.cd_max=[3.22, 3.24]", "reference.st=0.3"])
    assert case["reference"] == {"cd_max": [3.22, 3.24], "st": 0.3}


def test_generator_parameters_must_be_numbers(tmp_path):
    from pfem2mpi import geometry
    with pytest.raises(ValueError, match=re.escape("cavity: parameter 'size' = 'abc': expected a finite number")):
        geometry.generate("cavity", {"size": "abc"}, str(tmp_path / "x.msh"))
    assert not os.listdir(tmp_path)


def test_malformed_and_missing_files(tmp_path):
    with pytest.raises(CaseError, match="does not exist"):
        load_case(str(tmp_path / "missing.toml"))
    with pytest.raises(CaseError, match="malformed TOML"):
        load_case(write(tmp_path, "[mesh\nfile = 1"))


def test_expressions_evaluate_on_arrays():
    x = np.array([0.0, 0.205, 0.41])
    v = evaluate("4*1.5*y*(0.41-y)/0.41**2", 0 * x, x, 0.0)
    assert np.allclose(v, [0.0, 1.5, 0.0])
    assert np.allclose(evaluate(2, x, x, 1.0), 2.0)


def test_set_mesh_file_replaces_the_generator_on_every_shipped_case(tmp_path, monkeypatch):
    (tmp_path / "my.msh").write_text("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n")
    monkeypatch.chdir(tmp_path)                  # a --set path is relative to where one runs
    names = sorted(n for n in os.listdir(CASES) if n.endswith(".toml"))
    assert len(names) >= 7
    for name in names:
        case = load_case(os.path.join(CASES, name), ["mesh.file='my.msh'"])
        assert case["mesh"]["file"] == str(tmp_path / "my.msh")
        assert case["mesh"]["generator"] is None and case["mesh"]["params"] == {}
        # and back: a generator replaces the file
        again = load_case(os.path.join(CASES, name), ["mesh.file='my.msh'", "mesh.generator='cavity'"])
        assert again["mesh"]["file"] is None and again["mesh"]["generator"] == "cavity"


def test_three_component_velocities_and_the_mesh_dimension(tmp_path):
    from pfem2mpi.config import check_dimension
    from pfem2mpi.parallel import RunError
    case = load_case(write(tmp_path, BASE), ["boundary.lid.velocity=[1, 0, 0]",
                                             "boundary.walls.velocity=[0, 0, 0]"])
    assert case["initial"]["velocity"] == ["0", "0", "0"]      # an omitted initial velocity: d zeros
    check_dimension(case, 3, "'m.msh'")
    with pytest.raises(RunError, match=re.escape("boundary.lid.velocity has 3 components but the mesh "
                                                 "'m.msh' is 2D: give [vx, vy]")):
        check_dimension(case, 2, "'m.msh'")
    case2 = load_case(write(tmp_path, BASE))
    with pytest.raises(RunError, match=re.escape("is 3D: give [vx, vy, vz]")):
        check_dimension(case2, 3, "'m.msh'")
