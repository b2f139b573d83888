"""Case files: TOML read, defaults filled in, every key checked, command-line overrides applied.

A case is a plain nested dict after `load_case`; the schema below is the one place that says
which keys exist, their type and their default.  Unknown keys are errors, so a typo never
silently falls back to a default.
"""
import copy
import math
import os
import tomllib

from .expr import ExpressionError, allowed, parse

# the most sub-steps a particle may take in a step: its counters are 16-bit (particles.FIELDS)
MAX_SUBSTEPS = 32767


class CaseError(ValueError):
    """A problem with the case file: the message names the file, key and value."""


REQUIRED = object()

# section -> key -> (type, default).  `dict` values are free-form tables checked elsewhere.
SCHEMA = {
    "mesh": {
        "file": (str, None),        # a gmsh .msh (2.2 or 4.1; a .geo with --allow-geo)
        "generator": (str, None),   # or a built-in generator (pfem2mpi.geometry)
        "params": (dict, {}),       # its parameters
        "size_factor": (float, 1.0),  # gmsh Mesh.MeshSizeFactor for .geo files (--allow-geo)
        "max_cells": (int, 5_000_000),  # refuse to generate a mesh estimated above this
    },
    "fluid": {
        "density": (float, REQUIRED),
        "viscosity": (float, REQUIRED),   # dynamic viscosity mu
    },
    "time": {
        "dt": (float, REQUIRED),
        "end": (float, REQUIRED),
        "max_steps": (int, 0),            # 0: no limit
        "max_cfl": (float, 40.0),         # stop (a blow-up) when the max CFL exceeds this
    },
    "particles": {
        "min_per_subelement": (int, 1),
        "max_per_subelement": (int, 3),
        "initial_per_subelement": (int, 2),
        "substep_courant": (float, 0.25),   # sub-step length as a fraction of the cell size
        "max_substeps": (int, 50),
        "projection": (str, "linear"),     # shadow-region fit: "linear" (exact for linear fields) or "mean"
        "pic_fraction": (float, 0.1),      # blend of PIC (1: reset to the nodal field) into the paper's FLIP-style update (0)
    },
    "solver": {
        "theta_viscous": (float, 1.0),    # implicit viscous increment [M + theta dt K] (paper: 1/2, see solver.py)
        "theta_pressure": (float, 1.0),   # pressure increment [theta dt L + S] (paper: 1/2, see solver.py)
        "streamline_extrapolation": (float, 0.55),  # particles follow V^n + e (V^n - V^{n-1}); 0: paper
        "pressure_gradient": (str, "blend"),   # where grad p^n acts: "blend" (per node, "path" at
                                               # small local CFL, "trapezoidal" at large), "path"
                                               # (the paper) or "trapezoidal" (half at the
                                               # departure, half at the arrival); see solver.py
        "blend_cfl": (list, [2.0, 4.0]),             # "blend": path rule up to the first local
                                                    # CFL, trapezoidal from the second
        "halves_extrapolation": (float, 0.5),   # the trapezoidal halves' pressure part at t^n + b dt:
                                                # Pi^n + b (Pi^n - Pi^{n-1}), Pi = M_L^-1 G p; 0: at t^n
        "pressure_offcentring": (float, 0.0),       # trapezoidal weights 1/2 - e (departure), 1/2 + e
                                                    # (arrival); e > 0 damps the kl = pi mode
        "viscous": (str, "with_pressure"),  # K V^n: "with_pressure" (split like grad p^n: along
                                            # the path with its weight, the trapezoidal halves
                                            # with the rest), "path" (the paper: all in a^n
                                            # along the streamlines) or "mesh" (in step IV)
        "viscous_time": (str, "centred"),       # time level of the explicit K V the particles
                                            # integrate: "centred" (at t^{n+1/2-theta}, so that
                                            # with IV's implicit part the step's viscous force is
                                            # at t^{n+1/2}) or "first_order" (K V^n; see solver.py)
        "boundary_acceleration": (str, "extrapolated"),  # at velocity-boundary nodes:
                                            # "extrapolated" (the material acceleration where
                                            # the flow crosses, from the interior; see
                                            # boundary_accel.py) or "time_derivative" (dV_D/dt)
        "factorise": (str, "auto"),  # the two constant systems: "auto" (factorised once where
                                     # that pays, measured: fem.DIRECT_MAX_ROWS) or "never" (CG
                                     # with a preconditioner built once: the least memory)
        "petsc_options": (dict, {}),
    },
    "initial": {
        "velocity": (list, ["0", "0"]),
        "pressure": ((float, str), 0.0),   # a number or an expression (Dirichlet values win)
    },
    "forces": {
        "boundaries": (list, []),
        "reference_velocity": (float, 1.0),
        "reference_length": (float, 1.0),  # 2D coefficients 2 F / (rho U^2 L); and St = f L / U
        "reference_area": (float, 1.0),    # 3D coefficients 2 F / (rho U^2 A)
        "pressure_points": (list, []),     # [[x, y(, z)], ...]: p there every step (pressure.csv);
                                           # with two points, Delta p = p_0 - p_1 in the summary
        "average_from": (float, 0.0),     # start of the averaging window (time)
        "smooth_time": (float, 0.0),      # averaging of the signal for maxima; 0: 0.05 L_ref/U_ref
    },
    "output": {
        "progress_every": (int, 10),
        "plot": (bool, True),
        "every": (int, 0),                # XDMF/HDF5 field series every N steps (0: final fields only)
        "particles": (bool, False),       # the particles too, as a point cloud (particles.xdmf)
    },
    "checkpoint": {
        "every": (int, 0),                # HDF5 checkpoint every N steps (0: only at the end / on a stop)
        "keep": (int, 2),                 # keep the newest K complete checkpoints
        "at_end": (bool, True),           # one more at the end of the run
        "last_good": (bool, True),        # keep a copy of the state before each step, so that a
                                          # failed step checkpoints the last good one (costs one
                                          # copy of the particles: 57-73 bytes each)
        "rebalance": (bool, True),        # a restart on 2+ ranks partitions on the checkpoint's
                                          # flow (balance); false: as a fresh start does, so that
                                          # a chain of restarts on one rank count continues the
                                          # first run bit for bit
    },
    "reference": {},  # free: published values, numbers or [low, high]
}
# above about this max CFL, solver.pressure_gradient = "path" grows grid-scale waves (solver.py)
PATH_CFL = 5.0
BOUNDARY_KEYS = {"velocity": list, "pressure": (float, str)}


def parse_override(text):
    """'time.dt=0.005' -> (['time', 'dt'], 0.005); the value is read as TOML, else as a string."""
    if "=" not in text:
        raise CaseError(f"--set expects section.key=value, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip().split("."), value


# keys that exclude others: a --set of the key removes them from the case file's values
# (`--set mesh.file=my.msh` on a case with a generator uses the file, and drops the
# generator's parameters)
REPLACES = {("mesh", "file"): [("mesh", "generator"), ("mesh", "params")],
            ("mesh", "generator"): [("mesh", "file")]}


def apply_overrides(raw, overrides):
    for path, value in overrides:
        node = raw
        for k in path[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise CaseError(f"--set {'.'.join(path)}: {k} is not a section")
        for other in REPLACES.get(tuple(path), []):
            sec = raw.get(other[0])
            if isinstance(sec, dict):
                sec.pop(other[1], None)
        node[path[-1]] = value
    return raw


def finite_number(v):
    """A finite int or float (not bool); an integer too large for a float is not."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _typed(value, typ, where):
    if typ is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        if finite_number(value):
            return float(value)
        raise CaseError(f"{where} = {value!r}: expected a finite number")
    if typ is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if typ in (str, bool, list, dict) and isinstance(value, typ):
        return value
    if isinstance(typ, tuple):          # a number or an expression
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise CaseError(f"{where} = {value!r}: expected a number or an expression")
    raise CaseError(f"{where} = {value!r}: expected {typ.__name__}")


def check_expression(expr, where):
    """A number, or an expression of the documented forms (pfem2mpi.expr); raise CaseError
    naming the key, the value and the offending token otherwise."""
    if isinstance(expr, (int, float)) and not isinstance(expr, bool):
        if not finite_number(expr):
            raise CaseError(f"{where} = {expr!r}: expected a finite number")
        return
    if not isinstance(expr, str):
        raise CaseError(f"{where} = {expr!r}: expected a number or an expression in x, y, t")
    try:
        parse(expr)
    except ExpressionError as e:
        raise CaseError(f"{where} = {expr!r}: {e}; allowed: {allowed()}") from None


def check_name(name, source):
    """The case name names the default run directory results/<name>: one plain path component."""
    if (not isinstance(name, str) or not name or len(name) > 100 or name in (".", "..")
            or any(c in name for c in "/\\") or not name.isprintable()):
        raise CaseError(f"{source}: name = {name!r}: expected a short name that is one file name "
                        "(no '/', no control characters; it names the run directory "
                        "results/<name>)")


def check_reference(ref, source):
    """[reference]: each published value a finite non-zero number or an interval [low, high]."""
    for k, v in ref.items():
        if finite_number(v) and v != 0:
            continue
        if (isinstance(v, list) and len(v) == 2 and all(finite_number(x) for x in v)
                and v[0] <= v[1]):
            continue
        raise CaseError(f"{source}: reference.{k} = {v!r}: expected a non-zero number or an "
                        "interval [low, high] of numbers")


# (section, key) -> the values a choice key takes
CHOICES = {
    ("particles", "projection"): ("linear", "mean"),
    ("solver", "boundary_acceleration"): ("extrapolated", "time_derivative"),
    ("solver", "viscous_time"): ("centred", "first_order"),
    ("solver", "viscous"): ("with_pressure", "path", "mesh"),
    ("solver", "factorise"): ("auto", "never"),
    ("solver", "pressure_gradient"): ("trapezoidal", "path", "blend"),
}
# (section, key) -> (low, high, low_open, high_open, what the message says); None: unbounded
RANGES = {
    ("fluid", "density"): (0, None, True, False, "must be positive"),
    ("fluid", "viscosity"): (0, None, True, False, "must be positive"),
    ("time", "dt"): (0, None, True, False, "must be positive"),
    ("time", "max_cfl"): (0, None, True, False, "must be positive"),
    ("time", "end"): (0, None, True, False, "must be positive"),
    ("time", "max_steps"): (0, None, False, False, "must be >= 0 (0: no limit)"),
    ("particles", "max_substeps"): (1, MAX_SUBSTEPS, False, False,
                                    f"must be between 1 and {MAX_SUBSTEPS} (the particles "
                                    "count their sub-steps in 16 bits)"),
    ("particles", "pic_fraction"): (0, 1, False, False, "must be in [0, 1]"),
    ("particles", "substep_courant"): (0, 1, True, False, "must be in (0, 1]"),
    ("solver", "streamline_extrapolation"): (0, 1, False, False, "must be in [0, 1]"),
    ("solver", "halves_extrapolation"): (0, 1, False, False, "must be in [0, 1]"),
    ("solver", "pressure_offcentring"): (0, 0.5, False, False, "must be in [0, 1/2]"),
    ("solver", "theta_viscous"): (0, 1, True, False, "must be in (0, 1]"),
    ("solver", "theta_pressure"): (0, 1, True, False, "must be in (0, 1]"),
    ("output", "every"): (0, None, False, False, "must be >= 0 (0: off)"),
    ("output", "progress_every"): (1, None, False, False, "must be >= 1"),
    ("checkpoint", "every"): (0, None, False, False, "must be >= 0 (0: off)"),
    ("checkpoint", "keep"): (1, None, False, False, "must be >= 1"),
    ("mesh", "size_factor"): (0, None, True, False, "must be positive"),
    ("mesh", "max_cells"): (0, None, True, False, "must be positive"),
    ("forces", "reference_velocity"): (0, None, True, False, "must be positive"),
    ("forces", "reference_length"): (0, None, True, False, "must be positive"),
    ("forces", "reference_area"): (0, None, True, False, "must be positive"),
}


def validate(raw, source="<case>"):
    """Fill defaults and check every key; returns a new dict. Raises CaseError."""
    case = _filled(raw, source)
    case["name"] = raw.get("name", os.path.splitext(os.path.basename(source))[0])
    if "name" in raw:
        check_name(raw["name"], source)
    check_reference(case["reference"], source)
    _check_values(case, source)
    _check_particle_counts(case["particles"], source)
    _check_solver(case["solver"], source)
    if (case["mesh"]["file"] is None) == (case["mesh"]["generator"] is None):
        raise CaseError(f"{source}: [mesh] needs exactly one of 'file' or 'generator'")
    _check_initial(case["initial"], source)
    case["boundary"] = _boundaries(raw.get("boundary", {}), source)
    _check_dimension(raw, case, source)
    _check_forces(case, source)
    return case


def _filled(raw, source):
    """The schema's sections with every key typed, defaults filled in; unknown keys refused."""
    unknown = set(raw) - set(SCHEMA) - {"boundary", "name"}
    if unknown:
        raise CaseError(f"{source}: unknown section(s) {sorted(unknown)}; "
                        f"valid: {sorted(list(SCHEMA) + ['boundary', 'name'])}")
    case = {}
    for sec, keys in SCHEMA.items():
        given = raw.get(sec, {})
        if not isinstance(given, dict):
            raise CaseError(f"{source}: [{sec}] must be a table")
        if sec == "reference":
            case[sec] = copy.deepcopy(given)
            continue
        bad = set(given) - set(keys)
        if bad:
            raise CaseError(f"{source}: unknown key(s) {sorted(f'{sec}.{k}' for k in bad)}; "
                            f"valid in [{sec}]: {sorted(keys)}")
        out = {}
        for k, (typ, default) in keys.items():
            if k in given:
                out[k] = _typed(given[k], typ, f"{source}: {sec}.{k}")
            elif default is REQUIRED:
                raise CaseError(f"{source}: missing required key {sec}.{k}")
            else:
                out[k] = copy.deepcopy(default)
        case[sec] = out
    return case


def _check_values(case, source):
    """The choice keys (CHOICES) and the numeric ranges (RANGES)."""
    for (sec, k), values in CHOICES.items():
        v = case[sec][k]
        if v not in values:
            names = [repr(x) for x in values]
            expected = ", ".join(names[:-1]) + " or " + names[-1]
            raise CaseError(f"{source}: {sec}.{k} = {v!r}: expected {expected}")
    for (sec, k), (lo, hi, lo_open, hi_open, what) in RANGES.items():
        v = case[sec][k]
        ok = ((lo is None or (v > lo if lo_open else v >= lo))
              and (hi is None or (v < hi if hi_open else v <= hi)))
        if not ok:
            raise CaseError(f"{source}: {sec}.{k} = {v}: {what}")


def _check_particle_counts(p, source):
    if not 1 <= p["min_per_subelement"] <= p["max_per_subelement"] <= 3:
        raise CaseError(f"{source}: particles per sub-element must satisfy 1 <= min <= max <= 3, got "
                        f"min_per_subelement = {p['min_per_subelement']}, "
                        f"max_per_subelement = {p['max_per_subelement']}")
    if not p["min_per_subelement"] <= p["initial_per_subelement"] <= p["max_per_subelement"]:
        raise CaseError(f"{source}: particles.initial_per_subelement = {p['initial_per_subelement']}"
                        f" must lie between min and max per sub-element")


def _check_solver(s, source):
    bcfl = s["blend_cfl"]
    if (len(bcfl) != 2 or not all(finite_number(c) for c in bcfl)
            or not 0 <= bcfl[0] < bcfl[1]):
        raise CaseError(f"{source}: solver.blend_cfl = {bcfl!r}: expected two CFL numbers "
                        "0 <= low < high")


def _check_velocity(vel, where):
    if not isinstance(vel, list) or len(vel) not in (2, 3):
        raise CaseError(f"{where} = {vel!r}: expected [vx, vy] (2D) or [vx, vy, vz] (3D)")
    for i, e in enumerate(vel):
        check_expression(e, f"{where}[{i}]")


def _check_initial(initial, source):
    _check_velocity(initial["velocity"], f"{source}: initial.velocity")
    check_expression(initial["pressure"], f"{source}: initial.pressure")


def _boundaries(bcs, source):
    """[boundary.<name>]: each a velocity (wall, inflow) or a pressure (open) boundary."""
    if not isinstance(bcs, dict) or not bcs:
        raise CaseError(f"{source}: no [boundary.<name>] sections: every mesh boundary needs a condition")
    out = {}
    for name, bc in bcs.items():
        where = f"{source}: boundary.{name}"
        if not isinstance(bc, dict):
            raise CaseError(f"{where} must be a table")
        bad = set(bc) - set(BOUNDARY_KEYS)
        if bad:
            raise CaseError(f"{where}: unknown key(s) {sorted(bad)}; valid: {sorted(BOUNDARY_KEYS)}")
        if not bc:
            raise CaseError(f"{where}: give 'velocity' (wall or inflow) or 'pressure' (open boundary)")
        one = {}
        if "velocity" in bc:
            _check_velocity(bc["velocity"], f"{where}.velocity")
            one["velocity"] = list(bc["velocity"])
        if "velocity" in bc and "pressure" in bc:
            raise CaseError(f"{where}: gives both 'velocity' and 'pressure': a boundary is either "
                            "a velocity (wall, inflow) or a pressure (open) boundary")
        if "pressure" in bc:
            check_expression(bc["pressure"], f"{where}.pressure")
            one["pressure"] = bc["pressure"]
        out[name] = one
    return out


def _check_dimension(raw, case, source):
    """Every velocity of a case has d components; an initial velocity not given is zero in
    the boundaries' dimension."""
    given = [(f"boundary.{n}.velocity", len(bc["velocity"])) for n, bc in case["boundary"].items()
             if "velocity" in bc]
    if "velocity" in (raw.get("initial") or {}):
        given.insert(0, ("initial.velocity", len(case["initial"]["velocity"])))
    elif given:
        case["initial"]["velocity"] = ["0"] * given[0][1]
    for key, n in given[1:]:
        if n != given[0][1]:
            raise CaseError(f"{source}: {key} has {n} components but {given[0][0]} has "
                            f"{given[0][1]}: every velocity of a case has d components")


def _check_forces(case, source):
    for b in case["forces"]["boundaries"]:
        if b not in case["boundary"]:
            raise CaseError(f"{source}: forces.boundaries names {b!r}, which has no [boundary.{b}]")
    for k, pt in enumerate(case["forces"]["pressure_points"]):
        if not isinstance(pt, list) or len(pt) not in (2, 3) or not all(finite_number(v) for v in pt):
            raise CaseError(f"{source}: forces.pressure_points[{k}] = {pt!r}: expected [x, y] or "
                            "[x, y, z] (numbers)")


def load_case(path, overrides=()):
    """Read, override and validate a case file.  Mesh paths are made absolute."""
    if os.path.isdir(path):
        raise CaseError(f"case file {path!r} is a directory, not a TOML file")
    if not os.path.isfile(path):
        raise CaseError(f"case file {path!r} does not exist")
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise CaseError(f"{path}: malformed TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise CaseError(f"{path}: cannot be read: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise CaseError(f"{path}: cannot be read: {e.strerror or e}") from None
    overrides = [parse_override(o) for o in overrides]
    raw = apply_overrides(raw, overrides)
    case = validate(raw, path)
    case["source"] = path       # for messages; never compared at a restart, not written back
    if case["mesh"]["file"] is not None:
        # relative to the case file, or to the working directory when given with --set
        base = "." if ["mesh", "file"] in [k for k, _ in overrides] else os.path.dirname(path)
        mf = os.path.abspath(os.path.join(base, case["mesh"]["file"]))
        if not os.path.isfile(mf):
            raise CaseError(f"{path}: mesh.file = {case['mesh']['file']!r}: {mf} does not exist")
        if not os.access(mf, os.R_OK):
            raise CaseError(f"{path}: mesh.file = {case['mesh']['file']!r}: {mf} cannot be read")
        case["mesh"]["file"] = mf
    return case


def to_toml(case):
    """Write a resolved case back as TOML (for the run directory)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(v)

    lines = [f"name = {val(case['name'])}", ""]
    for sec, body in case.items():
        if sec in ("name", "boundary", "source"):
            continue
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in body.items() if v is not None]
        lines.append("")
    for name, bc in case["boundary"].items():
        lines.append(f"[boundary.{name}]")
        lines += [f"{k} = {val(v)}" for k, v in bc.items()]
        lines.append("")
    return "\n".join(lines)


def check_dimension(case, d, where):
    """The case's velocities have one component per mesh dimension d (known once the mesh is read)."""
    source = case.get("source", "the case")
    n = len(case["initial"]["velocity"])
    if n == d:
        return
    from .parallel import RunError
    key = next((f"boundary.{k}.velocity" for k, bc in case["boundary"].items() if "velocity" in bc),
               "initial.velocity")
    want = "[vx, vy]" if d == 2 else "[vx, vy, vz]"
    raise RunError(f"{source}: {key} has {n} components but the mesh {where} is {d}D: give {want}")
