"""Gmsh mesh generators for the pfem2mpi test cases.

Every generator builds a 2D or 3D domain with the OpenCASCADE kernel, names its boundaries
with physical groups of dimension d - 1 (curves in 2D, surfaces in 3D) and the domain with the
d-dimensional physical group "fluid", meshes it with linear simplices (3-node triangles in 2D,
4-node tetrahedra with 3-node boundary triangles in 3D; sizes set by gmsh size fields only)
and writes an ASCII gmsh .msh file, format 4.1, holding only the elements of physical groups.

    generate("dfg", {"size": 0.02}, "dfg.msh")

Kinds (see each function's docstring for geometry, boundary names, params):
2D "dfg", "cavity", "cylinder_box", "naca0012", "rectangle"; 3D "dfg3d", "cavity3d".

Written for the gmsh 4.8 Python API (Debian). If gmsh is already initialized
by the caller, the generator uses that session (and its global options are
changed by the ones set here); otherwise it initializes and finalizes gmsh.
"""

import contextlib
import math
import os

import gmsh
import numpy as np

from .config import finite_number

# --------------------------------------------------------------------------
# helpers


def _params(kind, params, **defaults):
    """Defaults updated with `params`; ValueError on an unknown key or a
    non-positive size."""
    params = dict(params or {})
    for key in params:
        if key not in defaults:
            raise ValueError(
                f"unknown parameter {key!r} for mesh kind {kind!r}; "
                f"valid parameters: {', '.join(defaults)}")
    p = {**defaults, **params}
    for key, value in params.items():
        default = defaults[key]
        numeric = default is None or (isinstance(default, (int, float)) and not isinstance(default, bool))
        if numeric and value is not None and not finite_number(value):
            raise ValueError(f"{kind}: parameter {key!r} = {value!r}: expected a finite number")
        if key.endswith("size") and value is not None and not value > 0:
            raise ValueError(f"{kind}: parameter {key!r} must be > 0, got {value!r}")
        if key.endswith("band") and not (isinstance(value, (int, float)) and value >= 0):
            raise ValueError(f"{kind}: parameter {key!r} must be >= 0, got {value!r}")
    return p


@contextlib.contextmanager
def _quiet_stderr():
    """Silence C-level stderr (gmsh prints errors there directly)."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _gmsh_ever_initialized():
    """False if gmsh.initialize() has never run in this process (then no other gmsh API call
    may be made, see _gmsh_initialized); True if it has, or if this cannot be told."""
    import ctypes
    try:        # gmsh's option context, created by the first initialize()
        return ctypes.c_void_p.in_dll(gmsh.lib, "_ZN3CTX9_instanceE").value is not None
    except (AttributeError, ValueError):
        return True


def _gmsh_initialized():
    """Whether gmsh is initialized (by us or by the caller).  gmsh 4.8 has no
    gmsh.isInitialized(), and its API calls made before the first initialize()
    are not safe: they report "Gmsh has not been initialized" with Msg::Error,
    which then reads General.AbortOnError from an option context that was just
    allocated and never initialized (CTX::CTX() leaves it as heap garbage), and
    exits the process with status 1 when that garbage happens to be 4 -- here
    with stderr silenced: the rare silent exit 1 of rank 0 at start-up.  So
    such a call is made only once gmsh has been initialized at least once in
    this process: after finalize() API calls raise (AbortOnError stays the
    API's 2), and an initialized gmsh always has at least one model."""
    if hasattr(gmsh, "isInitialized"):          # newer gmsh
        return bool(gmsh.isInitialized())
    if not _gmsh_ever_initialized():
        return False
    try:
        with _quiet_stderr():
            return len(gmsh.model.list()) > 0
    except Exception:
        return False


@contextlib.contextmanager
def _new_model(name):
    """A fresh gmsh model; initialize/finalize gmsh only if needed."""
    own = not _gmsh_initialized()
    if own:
        gmsh.initialize(readConfigFiles=False)  # no user gmshrc: deterministic
        # errors only, but printed: a fatal gmsh error exits the process, and with the
        # terminal off it would do so without a word
        gmsh.option.setNumber("General.Terminal", 1)
        gmsh.option.setNumber("General.Verbosity", 1)
    gmsh.model.add(name)
    try:
        yield
    finally:
        if own:
            gmsh.finalize()
        else:
            gmsh.model.remove()


def _rectangle(x0, y0, x1, y1):
    """Four OCC lines around [x0,x1]x[y0,y1]; returns (curve loop tag,
    dict side -> line tag) with sides "bottom", "right", "top", "left"."""
    occ = gmsh.model.occ
    p = [occ.addPoint(x0, y0, 0), occ.addPoint(x1, y0, 0),
         occ.addPoint(x1, y1, 0), occ.addPoint(x0, y1, 0)]
    sides = {name: occ.addLine(p[i], p[(i + 1) % 4])
             for i, name in enumerate(["bottom", "right", "top", "left"])}
    return occ.addCurveLoop(list(sides.values())), sides


def _distance_threshold(entities, size_min, size_max, dist_min, dist_max, dim=1):
    """Size field: size_min within dist_min of `entities` (curves, dim 1, or surfaces, dim 2),
    growing linearly to size_max at dist_max and beyond. Returns the field tag."""
    f = gmsh.model.mesh.field
    dist = f.add("Distance")
    f.setNumbers(dist, {1: "CurvesList", 2: "SurfacesList"}[dim], entities)
    # called "Sampling" in gmsh >= 4.9; a surface is sampled on a grid of about n x n points,
    # again at every mesh.generate (and the estimate makes ~17): 200 would cost dfg3d 0.2 s a
    # mesh, where 50 (a few mm on its cylinder) costs 0.03 s
    f.setNumber(dist, "NumPointsPerCurve", 200 if dim == 1 else 50)
    thr = f.add("Threshold")
    f.setNumber(thr, "InField", dist)
    f.setNumber(thr, "SizeMin", size_min)
    f.setNumber(thr, "SizeMax", size_max)
    f.setNumber(thr, "DistMin", dist_min)
    f.setNumber(thr, "DistMax", dist_max)
    return thr


def _box(xmin, xmax, ymin, ymax, size_in, size_out, thickness, zmin=0.0, zmax=0.0):
    """Size field: size_in inside the box (z in [zmin, zmax]: a plane rectangle by default),
    size_out farther than `thickness` outside it, linear in between. Returns the field tag."""
    f = gmsh.model.mesh.field
    box = f.add("Box")
    for key, value in [("XMin", xmin), ("XMax", xmax), ("YMin", ymin),
                       ("YMax", ymax), ("ZMin", zmin), ("ZMax", zmax),
                       ("VIn", size_in), ("VOut", size_out), ("Thickness", thickness)]:
        f.setNumber(box, key, value)
    return box


def _mesh_and_write(domain, groups, fields, path, max_cells=None, dim=2, per_section_cell=0):
    """Name the physical groups (groups: name -> tags of (dim - 1)-entities, the boundary; plus
    the dim-entity `domain` as "fluid"), mesh in `dim` dimensions with the minimum of `fields`
    as the only size source, and write `path` atomically as msh 4.1 ASCII.  per_section_cell:
    an extruded mesh's tetrahedra per triangle of its section (estimate_cells)."""
    model = gmsh.model
    model.occ.synchronize()
    for name, entities in groups.items():
        model.setPhysicalName(dim - 1, model.addPhysicalGroup(dim - 1, entities), name)
    model.setPhysicalName(dim, model.addPhysicalGroup(dim, [domain]), "fluid")

    f = model.mesh.field
    size = f.add("Min")
    f.setNumbers(size, "FieldsList", fields)
    f.setAsBackgroundMesh(size)

    for key, value in [
            ("Mesh.MeshSizeExtendFromBoundary", 0), ("Mesh.MeshSizeFromPoints", 0),
            ("Mesh.MeshSizeFromCurvature", 0), ("Mesh.Algorithm", 6),  # Frontal-Delaunay
            ("Mesh.Algorithm3D", 1), ("Mesh.Optimize", 1),  # Delaunay, then tet optimization
            ("Mesh.RecombineAll", 0), ("Mesh.ElementOrder", 1),
            ("General.NumThreads", 1), ("Mesh.SaveAll", 0),
            ("Mesh.MshFileVersion", 4.1), ("Mesh.Binary", 0)]:
        gmsh.option.setNumber(key, value)
    generate_mesh(max_cells, "the generated mesh", dim=dim, per_section_cell=per_section_cell)

    # gmsh picks the format from the extension, so the temporary name must
    # end in ".msh" (a bare "path.tmp" is rejected: "Unknown output file format")
    tmp = path + ".tmp.msh"
    gmsh.write(tmp)
    os.replace(tmp, path)


class TooLarge(ValueError):
    """The mesh asked for would have more cells (triangles, tetrahedra) than mesh.max_cells."""


CELLS = {2: "triangles", 3: "tetrahedra"}


def _cells(dim):
    return sum(len(t) for t in gmsh.model.mesh.getElements(dim)[1])


TARGET = {2: 2000, 3: 12000}   # cells of the coarse mesh an estimate scales up


def estimate_cells(size_factor=1.0, target=None, dim=2, per_section_cell=0):
    """Cells (triangles for dim 2, tetrahedra for dim 3) the current model's mesh would have,
    estimated without making it: the model is meshed with all sizes scaled by F = 2^16, 2^15, ...
    (Mesh.MeshSizeFactor) until a mesh has `target` cells (TARGET[dim]), and the count scales
    as F^dim: in 2D within 3% of the real count on every generator here, in 0.02-0.3 s.  In 3D
    the count of a coarse mesh grows by 6-7.6, not 8, when the sizes are halved (the layer of
    cells along the boundary), and F^3 alone overestimates by up to 30%: the count is taken as
    a F^-3 + b F^-2, fitted to the last two meshes (the coarser has 1,500 or more tetrahedra
    with the target 12,000: with fewer the fit is noisy, -12%): within -3.2%..+1.6% of the real
    count on the 3D generators from 90k to 1.6M tetrahedra (from a mesh of 12k-100k with sizes
    2 or 4 times the real ones, in 1-6 s); from 8 times or more (above ~5M tetrahedra) it may
    be some 15% low (cavity3d at size 0.005: 3.0e7, where F^3 from the real 168k at size 0.03
    gives 3.6e7; not meshed).
    A mesh whose count does not follow the factor (transfinite entities) counts as it is.  An
    extruded mesh (per_section_cell tetrahedra per triangle of its section, a fixed number of
    layers) grows as F^-2: its target is the 2D one in section triangles, and the 2D rule
    scales it (the 3D fit from a section of a hundred triangles was 5x high).
    Returns (estimate, whether the real mesh is in place: already meshed, or F reached 1)."""
    model = gmsh.model
    if target is None:
        target = TARGET[2] * per_section_cell if per_section_cell else TARGET[dim]
    grows = 2 if per_section_cell else dim      # the count goes as F^-grows
    if _cells(dim):                     # a .geo file that meshes itself ("Mesh 2;")
        return _cells(dim), True
    F, prev = 2.0 ** 16, None
    while True:
        gmsh.option.setNumber("Mesh.MeshSizeFactor", F * size_factor)
        model.mesh.generate(dim)
        n = _cells(dim)
        if n >= target or F <= 1.0:
            break
        model.mesh.clear()
        prev, F = n, F / 2.0
    done = F <= 1.0
    if not done:
        model.mesh.clear()
        if prev is None:                # the first mesh is already large: see how it scales
            gmsh.option.setNumber("Mesh.MeshSizeFactor", 2.0 * F * size_factor)
            model.mesh.generate(dim)
            prev = _cells(dim)
            model.mesh.clear()
    gmsh.option.setNumber("Mesh.MeshSizeFactor", size_factor)
    if done:
        return n, True
    if prev > n / 2 ** (grows - 1):     # the count does not follow the sizes
        return n, False
    if grows == 3:                      # n = A + B at F, prev = A / 8 + B / 4 at 2 F
        b = 8 * prev - n
        return (n - b) * F ** 3 + b * F ** 2, False
    return n * F ** grows, False


def generate_mesh(max_cells, what, size_factor=1.0, dim=None, per_section_cell=0):
    """Mesh the current model in `dim` dimensions (None: the model's dimension, 2 or 3),
    refusing (TooLarge) one estimated above max_cells cells (triangles, tetrahedra); says so
    when a large one is on its way (rank 0 alone meshes)."""
    import time
    if dim is None:
        dim = 3 if gmsh.model.getDimension() == 3 else 2
    estimate, done = estimate_cells(size_factor, dim=dim, per_section_cell=per_section_cell)
    if max_cells is not None and estimate > max_cells:
        raise TooLarge(f"{what}: the mesh would have about {estimate:.3g} {CELLS[dim]}, more "
                       f"than mesh.max_cells = {max_cells}: check the sizes (or raise "
                       f"mesh.max_cells)")
    if done:
        return
    t0 = time.perf_counter()
    if estimate > LARGE[dim]:
        print(f"pfem2mpi: gmsh is meshing about {estimate:.3g} {CELLS[dim]} ({what})", flush=True)
    gmsh.model.mesh.generate(dim)
    if estimate > LARGE[dim]:
        print(f"pfem2mpi: gmsh made the mesh in {time.perf_counter() - t0:.1f} s", flush=True)


# cells announced before meshing: about 5 s of gmsh on one core
LARGE = {2: 200_000, 3: 150_000}


# --------------------------------------------------------------------------
# generators


def dfg(params, path, max_cells=None):
    """Schafer-Turek DFG benchmark: channel [0,2.2]x[0,0.41] minus the
    cylinder of radius 0.05 centred at (0.2,0.2).

    Names: "inlet" (x=0), "outlet" (x=2.2), "walls" (y=0, y=0.41), "cylinder".
    Params: size (far field, 0.02), cylinder_size (size/4),
    wake_size (box x in [0.1,1], y in [0.1,0.3]; size/2).
    The size is cylinder_size up to distance 0.1 from the cylinder, growing
    to size at distance 0.3; wake_size grows to size within 0.1 of the box.
    """
    p = _params("dfg", params, size=0.02, cylinder_size=None, wake_size=None)
    size = p["size"]
    cylinder_size = p["cylinder_size"] or size / 4
    wake_size = p["wake_size"] or size / 2
    with _new_model("dfg"):
        occ = gmsh.model.occ
        outer, sides = _rectangle(0.0, 0.0, 2.2, 0.41)
        cylinder = occ.addCircle(0.2, 0.2, 0.0, 0.05)
        surface = occ.addPlaneSurface([outer, occ.addCurveLoop([cylinder])])
        groups = {"inlet": [sides["left"]], "outlet": [sides["right"]],
                  "walls": [sides["bottom"], sides["top"]], "cylinder": [cylinder]}
        fields = [_distance_threshold([cylinder], cylinder_size, size, 0.1, 0.3),
                  _box(0.1, 1.0, 0.1, 0.3, wake_size, size, 0.1)]
        _mesh_and_write(surface, groups, fields, path, max_cells)


def cavity(params, path, max_cells=None):
    """Lid-driven cavity: unit square [0,1]^2.

    Names: "lid" (y=1), "walls" (x=0, x=1, y=0).
    Params: size (0.02), wall_size (size at all four sides, default size;
    grows linearly to `size` at distance 0.2 from the sides).
    """
    p = _params("cavity", params, size=0.02, wall_size=None)
    size = p["size"]
    wall_size = p["wall_size"] or size
    with _new_model("cavity"):
        outer, sides = _rectangle(0.0, 0.0, 1.0, 1.0)
        surface = gmsh.model.occ.addPlaneSurface([outer])
        groups = {"lid": [sides["top"]],
                  "walls": [sides["left"], sides["bottom"], sides["right"]]}
        fields = [_distance_threshold(list(sides.values()), wall_size, size, 0.0, 0.2)]
        _mesh_and_write(surface, groups, fields, path, max_cells)


def cylinder_box(params, path, max_cells=None):
    """Flow past a cylinder at Re=1000 (the PFEM-2 paper's case): box
    [-upstream, downstream] x [-half_width, half_width] minus the cylinder of
    diameter 1 centred at the origin (the paper: 5, 15, 5).

    Names: "inlet" (x=-upstream), "outlet" (x=downstream), "sides"
    (y=-half_width, y=half_width), "cylinder".
    Params: size (far field, 0.5), cylinder_size (0.03),
    wake_size (box x in [0.5,10], y in [-2,2]; 0.034), upstream (5),
    downstream (15), half_width (5).
    The size grows from cylinder_size at distance 0.1 from the cylinder to
    size at distance 2, and from wake_size to size within 2 of the wake box.
    Defaults give 44,018 nodes / 87,811 triangles (the paper: 44,520 / 88,000).
    """
    p = _params("cylinder_box", params, size=0.5, cylinder_size=0.03, wake_size=0.034,
                upstream=5.0, downstream=15.0, half_width=5.0)
    for key, low in (("upstream", 1.0), ("downstream", 10.0), ("half_width", 2.5)):
        if not p[key] >= low:
            raise ValueError(f"cylinder_box: parameter {key!r} must be >= {low} "
                             f"(the cylinder and the wake box must fit), got {p[key]!r}")
    with _new_model("cylinder_box"):
        occ = gmsh.model.occ
        outer, sides = _rectangle(-p["upstream"], -p["half_width"], p["downstream"], p["half_width"])
        cylinder = occ.addCircle(0.0, 0.0, 0.0, 0.5)
        surface = occ.addPlaneSurface([outer, occ.addCurveLoop([cylinder])])
        groups = {"inlet": [sides["left"]], "outlet": [sides["right"]],
                  "sides": [sides["bottom"], sides["top"]], "cylinder": [cylinder]}
        fields = [_distance_threshold([cylinder], p["cylinder_size"], p["size"], 0.1, 2.0),
                  _box(0.5, 10.0, -2.0, 2.0, p["wake_size"], p["size"], 2.0)]
        _mesh_and_write(surface, groups, fields, path, max_cells)


def rectangle(params, path, max_cells=None):
    """A rectangle [x0, x1] x [y0, y1] of uniform size (for exact solutions).

    Names: "left" (x=x0), "right" (x=x1), "bottom" (y=y0), "top" (y=y1).
    Params: size (0.05), x0 (0), x1 (1), y0 (0), y1 (1).
    """
    p = _params("rectangle", params, size=0.05, x0=0.0, x1=1.0, y0=0.0, y1=1.0)
    if not (p["x1"] > p["x0"] and p["y1"] > p["y0"]):
        raise ValueError(f"rectangle: needs x1 > x0 and y1 > y0, got {p}")
    with _new_model("rectangle"):
        outer, sides = _rectangle(p["x0"], p["y0"], p["x1"], p["y1"])
        surface = gmsh.model.occ.addPlaneSurface([outer])
        groups = {"left": [sides["left"]], "right": [sides["right"]],
                  "bottom": [sides["bottom"]], "top": [sides["top"]]}
        fields = [_distance_threshold(list(sides.values()), p["size"], p["size"], 0.0, 1.0)]
        _mesh_and_write(surface, groups, fields, path, max_cells)


def _naca0012_points(n, alpha_deg):
    """Upper (trailing edge -> leading edge) and lower (leading -> trailing
    edge) NACA 0012 surface points, n per side with cosine spacing, chord 1,
    leading edge at the origin, rotated by -alpha about (0.25, 0) (nose up)."""
    a = math.radians(alpha_deg)

    def point(x, y):  # rotate by -a about (0.25, 0)
        dx = x - 0.25
        return (0.25 + dx * math.cos(a) + y * math.sin(a),
                -dx * math.sin(a) + y * math.cos(a))

    def thickness(x):  # closed trailing edge: y_t(1) = 0
        return 0.6 * (0.2969 * math.sqrt(x) - 0.1260 * x - 0.3516 * x**2
                      + 0.2843 * x**3 - 0.1036 * x**4)

    xs = [0.5 * (1 - math.cos(math.pi * i / (n - 1))) for i in range(n)]  # 0 -> 1
    upper = [point(x, thickness(x)) for x in reversed(xs)]
    lower = [point(x, -thickness(x)) for x in xs]
    upper[0] = lower[-1] = point(1.0, 0.0)   # exactly the same trailing edge
    return upper, lower


def naca0012(params, path, max_cells=None):
    """NACA 0012 airfoil (chord 1, leading edge at the origin, angle of
    attack alpha_deg nose up) in the box [-5,10]x[-5,5].

    Names: "inlet" (x=-5), "outlet" (x=10), "sides" (y=-5, y=5), "airfoil".
    Params: alpha_deg (4), size (far field, 0.5), airfoil_size (0.01),
    wake_size (box x in [0,4], y in [-0.5,0.5]; 0.05).
    The size is airfoil_size up to distance 0.36 from the airfoil, growing to
    size at distance 3; wake_size grows to size within 1 of the wake box.
    Defaults give 19,025 nodes / 37,746 triangles (the paper: 18,989 nodes).
    """
    p = _params("naca0012", params, alpha_deg=4.0, size=0.5,
                airfoil_size=0.01, wake_size=0.05)
    upper, lower = _naca0012_points(100, p["alpha_deg"])
    with _new_model("naca0012"):
        occ = gmsh.model.occ
        outer, sides = _rectangle(-5.0, -5.0, 10.0, 5.0)
        tags_up = [occ.addPoint(x, y, 0) for x, y in upper]
        tags_low = [tags_up[-1]] + [occ.addPoint(x, y, 0) for x, y in lower[1:-1]] + [tags_up[0]]
        airfoil = [occ.addSpline(tags_up), occ.addSpline(tags_low)]
        surface = occ.addPlaneSurface([outer, occ.addCurveLoop(airfoil)])
        groups = {"inlet": [sides["left"]], "outlet": [sides["right"]],
                  "sides": [sides["bottom"], sides["top"]], "airfoil": airfoil}
        fields = [_distance_threshold(airfoil, p["airfoil_size"], p["size"], 0.36, 3.0),
                  _box(0.0, 4.0, -0.5, 0.5, p["wake_size"], p["size"], 1.0)]
        _mesh_and_write(surface, groups, fields, path, max_cells)


def _planar_faces(axis, value, tol=1e-6):
    """The model's surfaces lying in the plane x_axis = value (after synchronize)."""
    faces = []
    for _, tag in gmsh.model.getEntities(2):
        box = gmsh.model.getBoundingBox(2, tag)
        if abs(box[axis] - value) < tol and abs(box[axis + 3] - value) < tol:
            faces.append(tag)
    return faces


def layer_heights(n, ratio):
    """Cumulative heights (0, 1] of n layers across [0, 1], thinnest at both ends: the
    thicknesses grow by `ratio` from each end to the middle (1: uniform)."""
    i = np.arange(n)
    t = float(ratio) ** np.minimum(i, n - 1 - i)
    return (np.cumsum(t) / t.sum()).tolist()


def dfg3d(params, path, max_cells=None):
    """Schafer-Turek DFG 3D benchmark (3D-1Z/2Z): channel [0,2.5]x[0,0.41]x[0,0.41] minus the
    cylinder of diameter 0.1, axis along z at (x, y) = (0.5, 0.2), through the full height.

    Names (surfaces): "inlet" (x=0), "outlet" (x=2.5), "walls" (y=0, y=0.41, z=0, z=0.41),
    "cylinder" (its lateral surface); the volume is "fluid".
    Params: size (far field, 0.05), cylinder_size (size/2.5), cylinder_band (0.05),
    wake_size (box x in [0.4,1.3], y in [0.1,0.3], all z; size/2).
    The size is cylinder_size up to distance cylinder_band from the cylinder, growing to size
    at distance cylinder_band + 0.15; wake_size grows to size within 0.1 of the box.
    Defaults give 9,472 nodes / 47,897 tetrahedra (3 s of gmsh on one core); the count goes as
    size^-3 (all sizes scaled together): size 0.07: 18,220 tetrahedra (1 s); 0.04: 90,835
    (5 s); 0.025: 362,957 (25 s); 0.02: 701,594 (1 min); 0.015: 1,644,563 (3 min, 1 GB).
    """
    p = _params("dfg3d", params, size=0.05, cylinder_size=None, wake_size=None, cylinder_band=0.05,
                layers=0, layer_ratio=1.0)
    size = p["size"]
    cylinder_size = p["cylinder_size"] or size / 2.5
    wake_size = p["wake_size"] or size / 2
    L, H = 2.5, 0.41
    layers, ratio = p["layers"], p["layer_ratio"]
    if not (isinstance(layers, (int, float)) and float(layers).is_integer() and layers >= 0):
        raise ValueError(f"dfg3d: parameter 'layers' must be a whole number >= 0 (0: not "
                         f"extruded), got {layers!r}")
    if not (isinstance(ratio, (int, float)) and ratio >= 1.0):
        raise ValueError(f"dfg3d: parameter 'layer_ratio' must be a number >= 1, got {ratio!r}")
    layers = int(layers)
    with _new_model("dfg3d"):
        occ = gmsh.model.occ
        if layers:      # the (x, y) section meshed in 2D, extruded in z layer by layer
            outer, _ = _rectangle(0.0, 0.0, L, H)
            circle = occ.addCircle(0.5, 0.2, 0.0, 0.05)
            section = occ.addPlaneSurface([outer, occ.addCurveLoop([circle])])
            out = occ.extrude([(2, section)], 0.0, 0.0, H, numElements=[1] * layers,
                              heights=layer_heights(layers, ratio), recombine=False)
            volume = next(e for e in out if e[0] == 3)
        else:
            box = occ.addBox(0.0, 0.0, 0.0, L, H, H)
            cylinder = occ.addCylinder(0.5, 0.2, 0.0, 0.0, 0.0, H, 0.05)
            (volume,), _ = occ.cut([(3, box)], [(3, cylinder)])
        occ.synchronize()
        groups = {"inlet": _planar_faces(0, 0.0), "outlet": _planar_faces(0, L),
                  "walls": _planar_faces(1, 0.0) + _planar_faces(1, H)
                  + _planar_faces(2, 0.0) + _planar_faces(2, H)}
        named = {t for tags in groups.values() for t in tags}
        groups["cylinder"] = [t for _, t in gmsh.model.getEntities(2) if t not in named]
        band = p["cylinder_band"]
        # (extruded: only the section at z = 0 is meshed by size, so the distance to its circle)
        fields = [_distance_threshold([circle], cylinder_size, size, band, band + 0.15) if layers
                  else _distance_threshold(groups["cylinder"], cylinder_size, size, band,
                                           band + 0.15, dim=2),
                  _box(0.4, 1.3, 0.1, 0.3, wake_size, size, 0.1, zmin=0.0, zmax=H)]
        _mesh_and_write(volume[1], groups, fields, path, max_cells, dim=3,
                        per_section_cell=3 * layers)


def cavity3d(params, path, max_cells=None):
    """Lid-driven cavity in 3D: unit cube [0,1]^3.

    Names (surfaces): "lid" (y=1), "walls" (x=0, x=1, y=0, z=0, z=1); the volume is "fluid".
    Params: size (0.05), wall_size (size at all six faces, default size;
    grows linearly to `size` at distance 0.2 from the faces).
    Defaults give 7,430 nodes / 37,141 tetrahedra (2 s of gmsh); size 0.03: 168,330 (11 s).
    """
    p = _params("cavity3d", params, size=0.05, wall_size=None)
    size = p["size"]
    wall_size = p["wall_size"] or size
    with _new_model("cavity3d"):
        volume = gmsh.model.occ.addBox(0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
        gmsh.model.occ.synchronize()
        lid = _planar_faces(1, 1.0)
        faces = [t for _, t in gmsh.model.getEntities(2)]
        groups = {"lid": lid, "walls": [t for t in faces if t not in lid]}
        fields = [_distance_threshold(faces, wall_size, size, 0.0, 0.2, dim=2)]
        _mesh_and_write(volume, groups, fields, path, max_cells, dim=3)


def box(params, path, max_cells=None):
    """A box [x0, x1] x [y0, y1] x [z0, z1] of uniform size (for exact solutions in 3D).

    Names (surfaces): "left" (x=x0), "right" (x=x1), "bottom" (y=y0), "top" (y=y1), "back"
    (z=z0), "front" (z=z1).  Params: size (0.1), x0, y0, z0 (0), x1, y1, z1 (1).
    """
    p = _params("box", params, size=0.1, x0=0.0, x1=1.0, y0=0.0, y1=1.0, z0=0.0, z1=1.0)
    lo, hi = [p["x0"], p["y0"], p["z0"]], [p["x1"], p["y1"], p["z1"]]
    if not all(b > a for a, b in zip(lo, hi)):
        raise ValueError(f"box: needs x1 > x0, y1 > y0 and z1 > z0, got {p}")
    with _new_model("box"):
        volume = gmsh.model.occ.addBox(*lo, *(b - a for a, b in zip(lo, hi)))
        gmsh.model.occ.synchronize()
        names = (("left", "right"), ("bottom", "top"), ("back", "front"))
        groups = {names[axis][side]: _planar_faces(axis, (lo, hi)[side][axis])
                  for axis in range(3) for side in range(2)}
        faces = [t for _, t in gmsh.model.getEntities(2)]
        fields = [_distance_threshold(faces, p["size"], p["size"], 0.0, 1.0, dim=2)]
        _mesh_and_write(volume, groups, fields, path, max_cells, dim=3)


# --------------------------------------------------------------------------
# public API

GENERATORS = {
    "dfg": dfg,
    "cavity": cavity,
    "cylinder_box": cylinder_box,
    "naca0012": naca0012,
    "rectangle": rectangle,
    "dfg3d": dfg3d,
    "cavity3d": cavity3d,
    "box": box,
}


def generate(kind, params, path, max_cells=None):
    """Write the mesh `kind` (a key of GENERATORS) with `params` to `path`; TooLarge if it would
    have more than max_cells cells (triangles in 2D, tetrahedra in 3D)."""
    if kind not in GENERATORS:
        raise ValueError(f"unknown mesh kind {kind!r}; valid kinds: {', '.join(GENERATORS)}")
    try:
        GENERATORS[kind](params, path, max_cells)
    except TooLarge as e:
        raise TooLarge(f"mesh.generator = {kind!r} with mesh.params = {params}: "
                       + str(e).removeprefix("the generated mesh: ")) from None
