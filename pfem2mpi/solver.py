"""The fixed-mesh PFEM-2 time step (Idelsohn et al. 2013, section 3.2, steps I to X).

Notation (P1 velocity V and pressure p on the nodes, rho and mu constant):
  M, M_L   consistent / lumped mass      K   viscous matrix (symmetric gradient)
  G        int N_i grad N_j (nodal force of a pressure gradient)
  C        int N_q div(N_j) (weak divergence)     L   int grad N . grad N
  S, S_Pi  pressure stabilisation int tau grad q . (grad p - Pi), Pi the projected grad p

  I    a^n = M_L^-1 (-K V^n - G p^n) / rho  (= (g - Pi)^n / rho); at Dirichlet nodes the
       material acceleration, extrapolated from the interior where the flow crosses the boundary
       (boundary_accel.py; all of it along the path, also for pressure_gradient = "trapezoidal")
  II   particles follow V^n with sub-steps, integrating x and v along the same path (X-IVAS);
       V and a are extrapolated to t^n + e dt (V^n + e (V^n - V^{n-1}); default e = 0.55),
       the viscous part of a to t^{n+1/2-theta_v} (solver.viscous_time, below)
  III  the particle increments v_p - V^n(x_p) are projected to the nodes:  dV^
  IV   [rho M + theta dt K] dV = rho M dV^             (implicit viscous correction)
       V~ = V^n + dV
  V    [theta dt L + S] dp = -rho C V~ - S p^n + S_Pi Pi^n      (pressure increment)
  VI   dPi = M_L^-1 G dp
  VIII V^{n+1} = V~ - theta dt / rho dPi  (Dirichlet values re-imposed)
  VII  particles: v_p += N(x_p) (V^{n+1} - V^n - dV^)   (the nodal correction, FLIP-style)
  IX   p^{n+1} = p^n + dp;  particles reseeded to [min, max] per sub-element
  X    t += dt

theta = 1/2 is the paper's dt/2 (trapezoidal increments); both are case options.  The defaults are
theta = 1 for both, because with 1/2
- the pressure increment is only neutrally stable: an error e in p^n comes back as -e in p^{n+1}
  (dp = -2e), so start-up pressure errors ring for ever (measured: the Re 100 cavity diverges
  at dt = 0.05);
- the viscous increment, explicit along the particle paths and implicit at the nodes, lets a
  slow instability grow (measured: DFG 2D-1 at dt = 0.02 leaves its steady state after t = 4 and
  starts shedding at Re = 20), while theta = 1 holds c_D steady.
The streamline extrapolation (solver.streamline_extrapolation, 0 = the paper's V^n; 1/2 makes the
trajectories and the acceleration integral second order in time); measured on DFG 2D-2 at
dt = 0.005 (max CFL 3.7), 0 -> 1/2: c_L max 1.35 -> 1.06, c_D max 3.33 -> 3.24, St 0.295 -> 0.302.
Where grad p^n acts on the particles (solver.pressure_gradient):
- "path" (the paper): integrated along the streamline with the viscous part, inside a^n.  With
  the increment dp at the arrival, a pressure wave exp(ikx) of p^n leaves the factor
  1 - F(k) in the next pressure, F the path average of exp(ikx) seen from the arrival
  (F = (1 - exp(-ik D)) / (ik D), D = |V| dt).  |1 - F| reaches 1.26 at k D = 4.1: waves of
  about 1.5 path lengths grow once the path spans several cells.  Measured: saw-tooth shear
  layers on the wall-refined Re 1000 cylinder mesh at dt 0.025 (max CFL 10-14) from t ~ 4, on
  a 47k-node DFG mesh at max CFL 6; fine at max CFL up to about 4-5 (config.PATH_CFL warns).
- "trapezoidal": half of grad p^n at the departure point (interpolated to each
  particle before it moves) and half at the arrival (added at the nodes before IV, handed to
  the particles with the correction VII): F = (1 + exp(-ik D)) / 2, |1 - F| <= 1 for all k
  (neutral only at k D = pi); off-centring e (weights 1/2 - e, 1/2 + e) gives |1 - F| <= 1 - 2 e
  at a first-order cost.  The dp solve stays incremental (a non-incremental or partly
  incremental pressure, tried, biased c_D mean by +6% on DFG 2D-2: the mismatch of L and the
  lumped C M_L^-1 G acts on all of p instead of on dp).  Measured on DFG 2D-2 at dt 0.005
  (max CFL 3.4): c_D max 3.283, c_L max 1.094, St 0.301 (path: 3.243, 1.060, 0.302); stable on
  the Re 1000 mesh at dt 0.025.
- "blend" (default): per node, the path rule with weight alpha = 1 up to a local CFL of blend_cfl[0]
  and 0 from blend_cfl[1] on (linear between), the trapezoidal halves with 1 - alpha: measured
  as accurate as "path" on DFG 2D-2 at dt 0.005 (c_L max 1.043 / 1.060) and as stable as
  "trapezoidal" on the Re 1000 mesh (100 time units at max CFL 13-14); see the README.  At
  dt 0.01 on DFG 2D-2 (max CFL 6.7) it gives c_L max +0.3% but St -3.1% (path: +13%, +0.6%).
  The path share is at t^n + e dt; the halves' pressure part at t^n + b dt
  (solver.halves_extrapolation = b, Solver.halves_field; b = 0: grad p^n as before 2026-12-22).
  The defaults b = 1/2, e = 0.55 (README, Validation): DFG 2D-2 on the 52k-triangle mesh at
  max CFL 9.2 St +0.1%, c_L max -1.5% (b = 0, e = 1/2: -3.4%, -9.8%); on the default mesh at
  dt 0.005 all three inside the published intervals (b = 0, e = 1/2: c_L max +2.9%).  e > 1/2
  is first order in time (Taylor-Green, README: the cost on the finest mesh).
The viscous force K V^n (solver.viscous) is explicit along the path and implicit in IV, the
same structure as grad p^n: a mode exp(ikx) of V^n returns as
g = [S + b (1 - F)] / (1 + b), S = exp(-ik D) the advection, b = dt nu k^2, F as above; for
b >> 1 (viscous number nu dt / h^2 of several) g -> 1 - F, so the path integral ("path", the
paper) grows the same waves as p^n on the path.  Measured: DFG 2D-1 with cylinder_size 0.002 at
dt 0.02 (nu dt / h^2 = 5, local CFL 4-5) grows grid waves round the cylinder from t ~ 3.3 and
blows up with cylinder_size 0.001.  "with_pressure" (default) splits K V^n like grad p^n
(blend: the node's path weight alpha along the path, 1 - alpha in the trapezoidal halves),
with the trapezoid's |g| <= 1: stable there, and on Kovasznay flow (h = 0.0125, max CFL 10.5)
L2 2.0e-3 against 1.13e-2 with "path"; "mesh" puts -dt K V^n in IV (g = S / (1 + b)).
The time level of the viscous force (solver.viscous_time): the particles integrate K V^n
(along the path at t^n + e, extrapolated with the streamlines; at t^n in the trapezoidal halves
and on the mesh) and IV adds theta_v dt K (V~ - V^n), so with theta_v = 1 the step's viscous
force sits at about t^{n+1}: first order in time.  "centred" gives the explicit part
K V at t^n + 1/2 - theta_v instead (for theta_v = 1 the mean of K V^n and K V^{n-1}), so that
the step's viscous force is at t^{n+1/2} + O(dt^2) while IV keeps the implicit damping
(a pure diffusion mode: |g|^2 -> 1/2 as nu dt k^2 grows).  Correcting IV's implicit part by
the Eulerian change V^n - V^{n-1} instead (tried) is unstable: an advected mode changes a
node by O(1) per step at CFL 1 (Kovasznay h = 0.025 at max CFL 1.6: L2 0.53).  Measured on
Taylor-Green, h = 0.025, max CFL 0.55 / 1.1 / 2.2 / 4.3: 4.05e-3 / 8.39e-3 / 1.80e-2 / 3.27e-2
-> 1.35e-3 / 2.03e-3 / 5.48e-3 / 1.38e-2; at max CFL 2 over h = 0.1 .. 0.0125 orders
1.93 / 2.20 / 2.26 (were 1.4 / 1.3 / 1.1).  A steady flow does not see it.
The matrices of IV and V are constant (dt is fixed during a run): assembled once per run and
factorised once (fem.direct_solver, Cholesky: MUMPS, or the whole factor on every rank for small
systems) or, in 3D, solved by CG with a preconditioner built once (fem.constant_solver).  The
operators that are only multiplied (K, G, and C, S, S_Pi in V's right-hand side) are applied
cell by cell (cellops.py), not stored; the viscous system, when solved by CG (3D), is stored as
its upper d x d blocks (SBAIJ).
"""
import time
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from . import backtrack, cellops, fem, particles as P
from .boundary import require_finite, setup as setup_bc
from .boundary_accel import BoundaryAcceleration
from .expr import evaluate_at
from .migration import Migrator
from .parallel import RunError, ghost_vec, release_freed_memory, rss_mb, update_ghosts
from .projection import nmom, project
from .simplex import point_str

STAGES = ["I_acceleration", "II_streamlines", "II_migration", "III_projection", "IV_viscous",
          "V_pressure", "VI_IX_correction", "reseed", "forces", "output", "checkpoint"]


class Nodal:
    """A nodal field: numpy array (n_local_nodes, bs) that is also the storage of a ghosted Vec."""

    def __init__(self, mesh, bs):
        nl = len(mesh.points)
        self.a = np.zeros((nl, bs))
        self.vec = PETSc.Vec().createGhostWithArray(mesh.ghost_nodes.astype(PETSc.IntType),
                                                    self.a.ravel(), size=(mesh.n_own_nodes * bs,
                                                                          mesh.n_nodes * bs),
                                                    bsize=bs, comm=mesh.comm)
        self.n_own = mesh.n_own_nodes

    @property
    def own(self):
        return self.a[:self.n_own]

    def update(self):
        update_ghosts(self.vec)


@dataclass
class Operators:
    # applied cell by cell, not stored (cellops.py)
    K: cellops.CellOperator       # K u
    G: cellops.CellOperator       # G p
    P_rhs: cellops.CellOperator   # -rho C u - S p + S_Pi Pi (stage V)
    A_v: PETSc.Mat        # rho M + theta_v dt K, Dirichlet rows and columns eliminated
    c_vel: float          # theta_v dt
    p_lift: PETSc.Mat
    ksp_v: PETSc.KSP
    ksp_p: PETSc.KSP
    ml: np.ndarray        # lumped mass of the owned nodes
    solver_mb: dict       # resident MB added by setting up ksp_v ("vel_") and ksp_p ("p_")

    def kinds(self):
        """The solvers the run has (summary.json `solvers`): per system ("vel_", "p_") the KSP,
        the preconditioner and the stored matrix's type (the same on every rank)."""
        return {p: {"ksp": k.getType(), "pc": k.getPC().getType(),
                    "matrix": k.getOperators()[0].getType()}
                for p, k in (("vel_", self.ksp_v), ("p_", self.ksp_p))}

    def destroy(self):
        """Free the solvers and matrices at the end of a run, in order, while MPI is up, rather
        than in PETSc's clean-up at Python's exit.  (It does not cure the heap corruption of
        SuperLU_DIST on both systems: see the README's Known limitations.)"""
        for obj in (self.ksp_v, self.ksp_p, self.A_v, self.p_lift):
            obj.destroy()


# particles sorted by (cell, id) every SORT_EVERY steps: on DFG 2D-2 (52k triangles, 2 ranks, 200
# developed steps) every 20 / 10 / 5 / 2 / 1 steps gave loops of 18.5-19.7 / 16.9 / 16.4-16.8 /
# 17.4 / 17.7 s, the streamline kernel 28-29 / 32 / 32-33 / 32 / 33 M sub-steps/s (the counting
# sort of Particles.sort: about 5 ms a step there)
SORT_EVERY = 5
# a particle further outside its cell than this (in barycentric coordinates) fails the health check
AUDIT_TOL = 1e-9


def fewest(counts):
    """(count, cell, sub-element) of the emptiest owned sub-element in counts (n_own_cells,
    d + 1), the first of the fewest; None without owned cells."""
    if not counts.size:
        return None
    j, k = np.unravel_index(int(np.argmin(counts)), counts.shape)
    return int(counts[j, k]), int(j), int(k)


def build_operators(mesh, bc, case, dt):
    """The constant operators: K, G and V's right-hand side applied cell by cell (cellops.py),
    the two implicit systems assembled and their solvers set up once (factorised, or CG with a
    preconditioner built once: fem.constant_solver)."""
    comm = mesh.comm
    rho, mu = case["fluid"]["density"], case["fluid"]["viscosity"]
    th_v, th_p = case["solver"]["theta_viscous"], case["solver"]["theta_pressure"]
    area, grad, d = mesh.area, mesh.grad, mesh.dim
    n = d + 1
    tau = fem.stabilisation_tau(mesh.h, mu / rho, dt)

    def vel(sl):                          # rho M + theta_v dt K
        return (rho * fem.element_vector_mass(area[sl], n, d)
                + th_v * dt * fem.element_viscous(area[sl], grad[sl], mu))

    def pres(sl):                         # theta_p dt L + S
        le = fem.element_laplace(area[sl], grad[sl])
        return th_p * dt * le + tau[sl, None, None] * le

    K, G, P_rhs = cellops.viscous(mesh, mu), cellops.gradient(mesh), cellops.pressure_rhs(mesh, tau, rho)

    fem.apply_options(case["solver"]["petsc_options"])    # the command line wins
    vfix = bc.vel_dof_mask(len(mesh.points), d)
    # no M and no lift: Solver.viscous.  CG + Jacobi (3D) needs only products and the diagonal:
    # the upper d x d blocks (SBAIJ)
    factorise = case["solver"]["factorise"]
    A_v = fem.assemble(mesh, vel, d, d, vfix, vfix,
                       symmetric=fem.default_iterative("vel_", d, mesh.n_nodes * d, factorise))
    pfix = bc.p_mask(len(mesh.points))
    A, p_lift = fem.assemble(mesh, pres, 1, 1, pfix, pfix, lift=True)
    mem = {}                          # resident MB each solver's set-up added (factor, AMG)
    m0 = rss_mb()
    ksp_v = fem.constant_solver(comm, A_v, "vel_", d, factorise)
    mem["vel_"] = rss_mb() - m0
    m0 = rss_mb()
    ksp_p = fem.constant_solver(comm, A, "p_", d, factorise)
    mem["p_"] = rss_mb() - m0
    release_freed_memory()            # the factorisation's work
    ml = np.zeros(len(mesh.points))
    np.add.at(ml, mesh.cells, fem.element_lumped_mass(area, n))
    return Operators(K, G, P_rhs, A_v, th_v * dt, p_lift, ksp_v, ksp_p,
                     ml[:mesh.n_own_nodes].copy(), mem)


def check_solve(ksp, what, step):
    """A failed iterative solve (an option chosen with -vel_/-p_ or solver.petsc_options) stops
    the run; the reason is the same on every rank."""
    reason = ksp.getConvergedReason()
    if reason < 0:
        raise RunError(f"step {step}: the {what} solver did not converge (PETSc reason {reason}, "
                       f"{ksp.getIterationNumber()} iterations); check the -{ksp.getOptionsPrefix()}"
                       "ksp_* options")


@dataclass
class State:
    V: Nodal
    p: Nodal
    parts: P.Particles
    t: float = 0.0
    step: int = 0
    V_prev: np.ndarray = None   # V^{n-1} and a^{n-1} (local nodes): streamline extrapolation
    A_prev: np.ndarray = None
    Pi_prev: np.ndarray = None  # M_L^-1 G p^{n-1} (local nodes): halves_extrapolation
    seeded: int = 0        # particle balance: seeded - outflow - deleted = alive (global sums)
    outflow: int = 0
    deleted: int = 0

    def snapshot(self, into=None):
        """Copies of everything a step changes that a checkpoint of the state before it needs
        (run.blown_up saves the last good step; restore leaves nsub, ntot and status at zero,
        which only that save follows).  `into`: the previous snapshot, whose buffers
        are reused while they are large enough, so that the copy made before every step
        allocates nothing (the copy costs about 2% of a 2D step: DFG 2D-2, 17.5 against 17.1 s
        without it)."""
        buf = {} if into is None else into["buf"]

        def copy(name, a):
            if a is None:
                return None
            b = buf.get(name)
            if b is None or b.shape[1:] != a.shape[1:] or len(b) < len(a):
                b = buf[name] = np.empty((len(a) + len(a) // 8 + 16,) + a.shape[1:], a.dtype)
            b[:len(a)] = a
            return b[:len(a)]
        return dict(V=copy("V", self.V.a), p=copy("p", self.p.a),
                    V_prev=copy("V_prev", self.V_prev), A_prev=copy("A_prev", self.A_prev),
                    Pi_prev=copy("Pi_prev", self.Pi_prev),
                    # the particle fields a checkpoint writes (60 of 73 bytes a particle in 3D)
                    parts={k: copy(k, getattr(self.parts, k)) for k in P.CHECKPOINT_FIELDS},
                    scalars=(self.t, self.step, self.seeded, self.outflow, self.deleted), buf=buf)

    def restore(self, snap):
        self.V.a[:] = snap["V"]
        self.p.a[:] = snap["p"]
        self.V_prev = None if snap["V_prev"] is None else snap["V_prev"].copy()
        self.A_prev = None if snap["A_prev"] is None else snap["A_prev"].copy()
        self.Pi_prev = None if snap["Pi_prev"] is None else snap["Pi_prev"].copy()
        self.parts = P.Particles(len(snap["parts"]["pid"]), **snap["parts"])
        self.t, self.step, self.seeded, self.outflow, self.deleted = snap["scalars"]


@dataclass
class Counters:
    seconds: dict = field(default_factory=lambda: {s: 0.0 for s in STAGES})
    substeps: int = 0
    kernel_seconds: float = 0.0  # inside the streamline kernel alone (part of II_streamlines)
    overruns: int = 0
    empty_nodes: int = 0
    backtrack_failed: int = 0
    backtrack_sent: int = 0      # hand-overs of empty nodes' paths to another rank (this run's)
    cfl_max: float = 0.0
    solves: int = 0          # this run's solves of each constant system, and their iterations
    iterations: dict = field(default_factory=lambda: {"vel_": 0, "p_": 0})
    setup_seconds: float = 0.0   # assembling the constant matrices and setting up their solvers
    start_rss_mb: float = 0.0    # resident memory before the mesh (imports, compiled kernels)


class Timer:
    """Accumulates wall time per stage and mirrors the stages as PETSc log events."""

    def __init__(self, counters):
        self.c = counters
        self.events = {s: PETSc.Log.Event(f"pfem2:{s}") for s in STAGES}

    def __call__(self, stage):
        timer = self

        class _Ctx:
            def __enter__(self):
                timer.events[stage].begin()
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.c.seconds[stage] += time.perf_counter() - self.t0
                timer.events[stage].end()
        return _Ctx()


class Solver:
    """Holds the constant data of a run (mesh, boundary conditions, operators, work fields) and
    advances a State one step at a time."""

    def __init__(self, mesh, case):
        self.mesh, self.case = mesh, case
        self.comm = mesh.comm
        d = mesh.dim
        self.rho = case["fluid"]["density"]
        self.mu = case["fluid"]["viscosity"]
        self.theta = case["solver"]["theta_pressure"]
        self.pc = case["particles"]
        self.extrapolation = case["solver"]["streamline_extrapolation"]
        self.halves_extrapolation = case["solver"]["halves_extrapolation"]
        self.pressure_gradient = case["solver"]["pressure_gradient"]
        eps = case["solver"]["pressure_offcentring"]
        self.w_departure, self.w_arrival = 0.5 - eps, 0.5 + eps
        self.bc = setup_bc(mesh, case)
        self.bc_unsteady = self.bc.time_dependent
        self.dt = case["time"]["dt"]
        t0 = time.perf_counter()
        self.ops = build_operators(mesh, self.bc, case, self.dt)
        setup_seconds = time.perf_counter() - t0
        self.migrator = Migrator(mesh)
        self.node_cell = np.zeros(len(mesh.points), dtype=np.int64)   # a local cell of each node
        self.node_cell[mesh.cells[::-1].ravel()] = np.repeat(np.arange(len(mesh.cells))[::-1], d + 1)
        # the smallest size of the cells around each node (the owner's value on the outer ghost
        # nodes too, whose cells are not all local: back-traced paths run there)
        node_h = Nodal(mesh, 1)
        node_h.a[:] = np.inf
        np.minimum.at(node_h.a[:, 0], mesh.cells.ravel(), np.repeat(mesh.h, d + 1))
        node_h.update()
        self.node_h = node_h.a[:, 0].copy()
        self.counters = Counters(setup_seconds=setup_seconds)
        self.reseeded = None       # (particles, step, stray, fewest) of the last reseeding
        self.timer = Timer(self.counters)
        # work fields
        self.A = Nodal(mesh, d)
        self.Pi = Nodal(mesh, d)
        self.dVhh = Nodal(mesh, d)
        self.dV = Nodal(mesh, d)
        self.Vt = Nodal(mesh, d)
        self.dPi = Nodal(mesh, d)
        self.corr = Nodal(mesh, d)
        self.grad_free = np.ones((len(mesh.points), 1))     # 0 at Dirichlet velocity nodes
        self.grad_free[self.bc.vel_nodes] = 0.0
        self.arrival_kick = np.zeros((len(mesh.points), d))  # the arrival half, for step VII
        self.dp = Nodal(mesh, 1)
        self.work2 = Nodal(mesh, d)
        self.blend = self.pressure_gradient == "blend"
        if self.blend:
            self.blend_cfl = case["solver"]["blend_cfl"]
        self.node_alpha = np.ones(len(mesh.points))
        self.rhs_v = self.ops.A_v.createVecLeft()
        self.KV = self.ops.A_v.createVecLeft()
        self.viscous_rule = case["solver"]["viscous"]
        self.viscous_on_path = self.viscous_rule != "mesh"
        # "centred": the explicit viscous force at t^n + ev, ev = 1/2 - theta_v, which IV's
        # theta_v dt K (V~ - V^n) moves to t^{n+1/2} (see viscous_time in the docstring)
        self.centred = case["solver"]["viscous_time"] == "centred"
        self.viscous_lead = 0.5 - case["solver"]["theta_viscous"]
        if self.centred:
            self.V_change = np.zeros((len(mesh.points), d))   # V^n - V^{n-1}
            self.KdV_old = self.ops.A_v.createVecLeft()
            self.A_shift = Nodal(mesh, d)
        self.centre_now = False
        # M_L^-1 G p^n, with M_L^-1 K V^n where the viscous force follows grad p^n's split
        self.split = Nodal(mesh, d) if self.viscous_rule == "with_pressure" else self.Pi
        self.boundary_accel = BoundaryAcceleration(mesh, self.bc, case["solver"]["boundary_acceleration"])
        self.a_interior = Nodal(mesh, d)     # what the particles integrate, all shares together
        self.A_time = np.zeros((len(mesh.points), d))   # dV_D/dt at velocity nodes, 0 elsewhere
        self.rhs_p = self.ops.p_lift.createVecLeft()
        self.K_dV = self.ops.A_v.createVecLeft()
        self.y_free = self.ops.A_v.createVecRight()
        self.fix_p = self.ops.p_lift.createVecLeft()
        self.mom = ghost_vec(self.comm, mesh.n_own_nodes, mesh.n_nodes,
                             mesh.ghost_nodes.astype(PETSc.IntType), nmom(d))
        self.ml2 = np.repeat(self.ops.ml, d)
        vn = self.bc.vel_nodes
        self.vdof_own = np.concatenate([d * vn[vn < mesh.n_own_nodes] + a for a in range(d)])
        self.vn_own = vn < mesh.n_own_nodes
        self.pn_own = self.bc.p_nodes < mesh.n_own_nodes

    # ------------------------------------------------------------------ initial state
    def initial_state(self):
        mesh = self.mesh
        V, p = Nodal(mesh, mesh.dim), Nodal(mesh, 1)
        ev = self.case["initial"]["velocity"]
        for a, e in enumerate(ev):
            V.a[:, a] = evaluate_at(e, mesh.points, 0.0)
        require_finite(self.comm, V.a, mesh.points, mesh.node_mid,
                       self.case.get("source", "the case"), "initial.velocity", tuple(ev), 0.0)
        V.a[self.bc.vel_nodes] = self.bc.velocity(mesh, 0.0)
        ep = self.case["initial"]["pressure"]
        p.a[:, 0] = evaluate_at(ep, mesh.points, 0.0)
        require_finite(self.comm, p.a, mesh.points, mesh.node_mid,
                       self.case.get("source", "the case"), "initial.pressure", (ep,), 0.0)
        if self.bc.pinned:      # the pressure is fixed to 0 at mesh node 0: shift to match
            own0 = mesh.node_mid[:mesh.n_own_nodes] == 0
            p.a[:, 0] -= self.comm.allreduce(float(p.a[:mesh.n_own_nodes, 0][own0].sum()))
        p.a[self.bc.p_nodes, 0] = self.bc.pressure(mesh, 0.0)
        parts = P.initial_particles(mesh, self.pc["initial_per_subelement"], V.a)
        s = State(V, p, parts)
        s.seeded = self.comm.allreduce(len(parts), op=MPI.SUM)
        return s

    # ------------------------------------------------------------------ the step
    def step(self, s):
        """Advance the state s by one step (stages I to X); returns V^n (for the forces)."""
        t1 = s.t + self.dt
        VD0 = self.bc.velocity(self.mesh, s.t)
        VD1 = self.bc.velocity(self.mesh, t1)
        if self.bc_unsteady:        # values at t = 0 were checked in setup_bc
            self.bc.check_velocity(self.comm, self.mesh, VD1, t1)
        Vs, As = self.acceleration(s, VD0, VD1)
        self.streamlines(s, Vs, As)
        self.projection(s, Vs, As, VD1)
        self.viscous(s, VD1)
        self.pressure(s, t1)
        V0 = self.correction(s, VD1)
        with self.timer("reseed"):
            r = P.reseed(self.mesh, s.parts, self.pc["min_per_subelement"],
                         self.pc["max_per_subelement"], s.step + 1, s.V.a, tol=AUDIT_TOL)
            s.seeded += self.comm.allreduce(r.added, op=MPI.SUM)
            s.deleted += self.comm.allreduce(r.deleted, op=MPI.SUM)
        s.t = t1
        s.step += 1
        # the audit of this set at this step, for health(): its fewest particles in a sub-element
        # (not the counts, n_own_cells x (d + 1), kept through the next step's peak)
        self.reseeded = (s.parts, s.step, r.stray, fewest(r.counts))
        return V0

    def acceleration(self, s, VD0, VD1):
        """I: the nodal acceleration A and the projected pressure gradient Pi = M_L^-1 G p^n;
        returns the fields the particles follow: V^n and a^n, or extrapolated to t^n + e dt."""
        mesh, ops, bc, dt = self.mesh, self.ops, self.bc, self.dt
        e = self.extrapolation
        extrapolate = e and s.V_prev is not None
        Vs = (1.0 + e) * s.V.a - e * s.V_prev if extrapolate else s.V.a
        with self.timer("I_acceleration"):
            self.Pi.own[:] = ops.G.apply(s.p.a)               # G p
            ops.K.mult(s.V.a, into=self.KV)                   # K V
            self.centre_now = self.centred and s.V_prev is not None
            if self.centre_now:                               # K (V^n - V^{n-1})
                np.subtract(s.V.a, s.V_prev, out=self.V_change)
                ops.K.mult(self.V_change, into=self.KdV_old)
            if self.blend:          # p^n along the path with the weight alpha of each node
                self.path_weight(Vs)
                w = self.node_alpha[:mesh.n_own_nodes, None]
            else:                   # p^n along the path or not
                w = 1.0 if self.pressure_gradient == "path" else 0.0
            wv = {"path": 1.0, "mesh": 0.0}.get(self.viscous_rule, w)  # K V^n: with p^n's weight
            self.interior_accelerations(w, wv, e if extrapolate else 0.0)
            self.halves = self.halves_field(s, extrapolate)
            # velocity-boundary nodes: the material acceleration (boundary_accel.py)
            vn = bc.vel_nodes
            self.A.a[vn[self.vn_own]] = self.boundary_accel(self.a_interior.a, VD0, VD1, dt)[self.vn_own]
            self.A.update()
            self.A_time[vn] = (VD1 - VD0) / dt
        As = (1.0 + e) * self.A.a - e * s.A_prev if extrapolate else self.A.a
        if self.centre_now and self.viscous_on_path:
            As = As + self.A_shift.a
        s.V_prev, s.A_prev = s.V.a.copy(), self.A.a.copy()
        return Vs, As

    def halves_field(self, s, extrapolate):
        """The field the trapezoidal halves give the particles: split^n (M_L^-1 (G p^n + K V),
        K V at its viscous_time level), with halves_extrapolation b its pressure part at
        t^n + b dt: split^n + b (Pi^n - Pi^{n-1}), Pi = M_L^-1 G p (b = 1/2: at t^{n+1/2}, the
        level of the path share and of the streamlines).  Keeps Pi^n in s.Pi_prev."""
        b = self.halves_extrapolation
        if not b or self.pressure_gradient not in ("trapezoidal", "blend"):
            return self.split.a
        out = self.split.a
        if extrapolate and s.Pi_prev is not None:
            out = out + b * (self.Pi.a - s.Pi_prev)
        s.Pi_prev = self.Pi.a.copy()
        return out

    def interior_accelerations(self, w, wv, e_used):
        """From K V^n (self.KV) and G p^n (self.Pi, divided by M_L here): A's interior rows (the
        path shares w of grad p^n and wv of K V^n), the trapezoidal halves' field `split`, the
        interior acceleration for boundary_accel.py and, with viscous_time = "centred", the
        path share's shift A_shift from t^n + e_used to t^n + ev (ghosts updated)."""
        mesh, rho, d = self.mesh, self.rho, self.mesh.dim
        ml = self.ops.ml[:, None]
        ev = self.viscous_lead               # explicit K V at t^n + ev ("centred")
        with self.KV as kv:
            kv = kv.reshape(-1, d)
            self.A.own[:] = -(wv * kv + w * self.Pi.own) / (rho * ml)
            if self.split is not self.Pi:         # what the trapezoidal halves split
                self.split.own[:] = (self.Pi.own + kv) / ml
            if self.centre_now and self.viscous_on_path:   # ("mesh": IV takes the shift)
                with self.KdV_old as kdo:
                    kdo = kdo.reshape(-1, d)
                    if self.split is not self.Pi:
                        self.split.own[:] += ev * kdo / ml
                    self.A_shift.own[:] = -((ev - e_used) * wv * kdo) / (rho * ml)
                self.A_shift.own[self.bc.vel_nodes[self.vn_own]] = 0.0
                self.A_shift.update()
            if self.boundary_accel.mode == "extrapolated":
                on_path = 0.0 if self.viscous_rule == "mesh" else 1.0
                self.a_interior.own[:] = -(on_path * kv + self.Pi.own) / (rho * ml)
        self.Pi.own[:] /= ml
        self.Pi.update()
        if self.split is not self.Pi:
            self.split.update()
        if self.boundary_accel.mode == "extrapolated":   # the same on every rank
            self.a_interior.update()

    def streamlines(self, s, Vs, As):
        """II: (trapezoidal: the departure half of grad p^n first, given to the particles in the
        sub-step count's pass and so timed in II since 2026-12-18) the particles follow Vs with
        sub-steps, integrating As along the same path (X-IVAS), migrating between ranks; those
        that leave through an open boundary are removed and counted."""
        mesh, parts, dt = self.mesh, s.parts, self.dt
        kick, coef = None, 0.0
        if self.pressure_gradient in ("trapezoidal", "blend"):
            # the departure half of grad p^n (zero at Dirichlet nodes, whose known acceleration
            # A carries it), given to the particles in the sub-step count's pass
            with self.timer("I_acceleration"):
                share = (1.0 - self.node_alpha)[:, None] if self.blend else 1.0
                kick = share * self.grad_free * self.halves
                coef = self.w_departure * dt / self.rho
        with self.timer("II_streamlines"):
            P.substeps(parts.x, parts.cell, Vs, dt, self.pc["substep_courant"],
                       self.pc["max_substeps"], mesh.points, mesh.cells, mesh.bary, mesh.h,
                       parts.nsub, parts.ntot, v=parts.v, kick=kick, coef=coef)
            parts.status[:] = P.ACTIVE
            forms = P.cell_forms(np.hstack([Vs, As]), mesh.cells, mesh.bary)

            def integrate(pp):
                t0 = time.perf_counter()
                taken, over = P.advect(pp.x, pp.v, pp.cell, pp.nsub, pp.ntot, dt, pp.status,
                                       Vs, As, mesh.points, mesh.cells, mesh.bary, mesh.nbr,
                                       self.bc.edge_kind, mesh.n_own_cells, A_time=self.A_time,
                                       forms=forms)
                self.counters.kernel_seconds += time.perf_counter() - t0
                self.counters.substeps += taken
                self.counters.overruns += over

            self.migrator.run(parts, integrate)
            forms = None        # (27 MB on DFG 3D-1Z: gone before the compaction and the sort)
            out = parts.status == P.OUTFLOW
            s.outflow += self.comm.allreduce(int(out.sum()), op=MPI.SUM)
            gone = out | (parts.status == P.GONE)
            if gone.any():
                parts.keep(~gone)
            if s.step % SORT_EVERY == 0:
                parts.sort()      # memory locality for the kernels; results do not depend on it
        self.counters.seconds["II_migration"] = self.migrator.seconds

    def path_weight(self, Vs):
        """"blend": per node, the weight of the path integral of grad p^n against the
        trapezoidal rule: 1 up to a local CFL |V| dt / h of blend_cfl[0], 0 from blend_cfl[1]
        on, linear between (the path rule where it is accurate and stable, the trapezoid where
        it grows waves: see the module docstring).  The particles integrate alpha (-Pi / rho)
        along their paths (inside A) and get (1 - alpha) of each trapezoidal half."""
        c0, c1 = self.blend_cfl
        node_cfl = np.linalg.norm(Vs, axis=1) * self.dt / self.node_h
        self.node_alpha = np.clip((c1 - node_cfl) / (c1 - c0), 0.0, 1.0)

    def projection(self, s, Vs, As, VD1):
        """III: the particle increments v_p - V^n(x_p) projected to the nodes: dVhh."""
        mesh, bc, parts, dt, rho = self.mesh, self.bc, s.parts, self.dt, self.rho
        with self.timer("III_projection"):
            fallback = dt * self.A.a             # the increments v_p - V^n(x_p), projected
            self.dVhh.a[:], empty = project(mesh, parts.x, parts.v, parts.cell, self.mom,
                                            fallback, linear=self.pc["projection"] == "linear",
                                            minus=s.V.a)
            trapezoid = self.pressure_gradient in ("trapezoidal", "blend")
            if trapezoid:
                share = (1.0 - self.node_alpha)[:, None] if self.blend else 1.0
                split = share * self.halves
            # nodes no particle reached: a virtual particle traced back along the streamline,
            # integrating all of the acceleration along its path (also the share the real
            # particles get as trapezoidal halves; Kovasznay flow, h = 0.025, max CFL 5.2 /
            # 10.4: L2 1.89e-3 / 7.08e-3 -> 8.3e-4 / 1.6e-3 against the halves at the node)
            # (on every rank: paths cross into other ranks' cells, backtrack.py)
            A_path = As - (self.grad_free * split) / rho if trapezoid else As
            gone, sent = backtrack.trace(
                mesh, self.migrator.local_cell, empty, self.node_cell, Vs, A_path, self.A_time,
                dt, self.pc["substep_courant"], self.pc["max_substeps"], self.node_h,
                bc.edge_kind, self.dVhh.a)
            self.counters.backtrack_failed += gone
            self.counters.backtrack_sent += sent
            if trapezoid:               # the arrival half of grad p^n, at the nodes (VII hands it
                self.arrival_kick[:] = -(self.w_arrival * dt / rho) * split   # to the particles)
                self.dVhh.a[:] += self.arrival_kick
                self.dVhh.a[empty] -= self.arrival_kick[empty]
            # at velocity-boundary nodes the increment is known; the projection's value there
            # (a fit over a one-sided shadow region) reached the interior through the mass
            # matrix of IV and the particle correction VII (Kovasznay flow, h = 0.05: single
            # nodes next to a boundary crossed by the flow off by 0.2-0.8; L2 error 3.2e-2 ->
            # 7.0e-3, see the README's verification)
            self.dVhh.a[bc.vel_nodes] = VD1 - s.V.a[bc.vel_nodes]
            self.arrival_kick[bc.vel_nodes] = 0.0
            self.dVhh.update()
            self.counters.empty_nodes += len(empty)

    def viscous(self, s, VD1):
        """IV: [rho M + theta dt K] dV = rho M dVhh (- dt K V^n for solver.viscous = "mesh");
        V~ = V^n + dV."""
        ops, bc, dt = self.ops, self.bc, self.dt
        with self.timer("IV_viscous"):
            # fixed values of the increment: V_D(t^{n+1}) - V^n at Dirichlet dofs
            fixv = self.work2
            fixv.a[:] = 0.0
            fixv.a[bc.vel_nodes] = VD1 - s.V.a[bc.vel_nodes]
            # rho M dVhh - A x_fixed on the free rows (A = rho M + theta dt K, x_fixed = fixv):
            # with y = dVhh - fixv, zero at the fixed dofs (there dVhh = fixv, stage III), that
            # is A_v y - theta dt K dVhh, A_v the eliminated system: neither M nor the lift
            # (free rows, fixed columns of A) is stored
            with self.y_free as y:
                y[:] = self.dVhh.own.ravel()
                y[self.vdof_own] = 0.0
            ops.A_v.mult(self.y_free, self.rhs_v)
            ops.K.mult(self.dVhh.a, into=self.K_dV)
            self.rhs_v.axpy(-ops.c_vel, self.K_dV)
            if not self.viscous_on_path:          # the viscous force of V^n on the mesh
                self.rhs_v.axpy(-dt, self.KV)
                if self.centre_now:
                    self.rhs_v.axpy(-dt * self.viscous_lead, self.KdV_old)   # at t^n + ev
            with self.rhs_v as r:
                r[self.vdof_own] = fixv.own.ravel()[self.vdof_own]
            ops.ksp_v.solve(self.rhs_v, self.dV.vec)
            check_solve(ops.ksp_v, "viscous (vel_)", s.step + 1)
            self.counters.solves += 1
            self.counters.iterations["vel_"] += ops.ksp_v.getIterationNumber()
            self.Vt.own[:] = s.V.own + self.dV.own
            self.Vt.update()

    def pressure(self, s, t1):
        """V: [theta dt L + S] dp = -rho C V~ - S p^n + S_Pi Pi^n, dp = p_D - p^n at pressure
        nodes."""
        mesh, ops, bc = self.mesh, self.ops, self.bc
        with self.timer("V_pressure"):
            fixp = self.dp
            fixp.a[:] = 0.0
            pD1 = bc.pressure(mesh, t1)
            if self.bc_unsteady:
                bc.check_pressure(self.comm, mesh, pD1, t1)
            fixp.a[bc.p_nodes, 0] = pD1 - s.p.a[bc.p_nodes, 0]
            ops.P_rhs.mult(self.Vt.a, s.p.a, self.Pi.a, into=self.rhs_p)   # -rho C V~ - S p + S_Pi Pi
            ops.p_lift.mult(fixp.vec, self.fix_p)
            self.rhs_p.axpy(-1.0, self.fix_p)
            pdofs = bc.p_nodes[self.pn_own]
            with self.rhs_p as r:
                r[pdofs] = fixp.a[pdofs, 0]
            ops.ksp_p.solve(self.rhs_p, self.dp.vec)
            check_solve(ops.ksp_p, "pressure (p_)", s.step + 1)
            self.counters.iterations["p_"] += ops.ksp_p.getIterationNumber()
            self.dp.update()

    def correction(self, s, VD1):
        """VI-IX: V^{n+1} = V~ - theta dt / rho M_L^-1 G dp (Dirichlet values re-imposed), the
        particles get the nodal change since the projection (FLIP, with the PIC blend), p += dp.
        Returns V^n."""
        mesh, bc, parts, dt, rho = self.mesh, self.bc, s.parts, self.dt, self.rho
        with self.timer("VI_IX_correction"):
            self.dPi.own[:] = self.ops.G.apply(self.dp.a)
            self.dPi.own[:] /= self.ops.ml[:, None]
            V0 = s.V.a.copy()
            s.V.own[:] = self.Vt.own - self.theta * dt / rho * self.dPi.own
            s.V.a[bc.vel_nodes[self.vn_own]] = VD1[self.vn_own]
            s.V.update()
            # particle correction: the nodal change since the projection
            self.corr.a[:] = s.V.a - (V0 + self.dVhh.a)
            if self.pressure_gradient in ("trapezoidal", "blend"):
                self.corr.a[:] += self.arrival_kick   # the particles did not get the arrival half yet
            P.correct(self.corr.a, s.V.a, self.pc["pic_fraction"], parts.x, parts.cell,
                      mesh.cells, mesh.bary, parts.v)
            s.p.own[:] += self.dp.own
            s.p.update()
        return V0

    # ------------------------------------------------------------------ diagnostics
    def cell_cfl(self, V):
        """|V| dt / h of the owned cells, |V| the mean of the vertex speeds."""
        m = self.mesh
        node_speed = np.sqrt(np.einsum("ij,ij->i", V.a, V.a))   # (5x cheaper than the norm of
        sp = node_speed[m.cells[:m.n_own_cells]].mean(axis=1)  # V at every cell's vertices)
        return sp * self.dt / m.h[:m.n_own_cells]

    def balance(self, s):
        alive = self.comm.allreduce(len(s.parts), op=MPI.SUM)
        return alive, s.seeded - s.outflow - s.deleted

    def health(self, s, max_cfl):
        """The per-step invariants (collective): (problem, cfl_max, cfl_mean, alive), problem None
        or a message saying what is wrong and where.  Checked, in this order: finite velocity and
        pressure, max CFL <= max_cfl, every particle inside an owned cell, at least
        min_per_subelement particles in every sub-element after reseeding, the particle balance."""
        m, comm = self.mesh, self.comm
        msg = None
        bad = ~(np.isfinite(s.V.own).all(axis=1) & np.isfinite(s.p.own[:, 0]))
        c = self.cell_cfl(s.V)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            msg = (f"velocity or pressure is not finite (NaN/Inf) at mesh node {int(m.node_mid[i])} "
                   f"at {point_str(m.points[i])} and {int(bad.sum())} other owned node(s) of rank {comm.rank}")
        elif len(c) and c.max() > max_cfl:
            j = int(np.argmax(c))
            msg = (f"max CFL {c[j]:.3g} exceeds time.max_cfl = {max_cfl:g} in mesh cell "
                   f"{int(m.cell_gid[j])} at {point_str(m.points[m.cells[j]].mean(axis=0))}")
        else:
            pt = s.parts
            parts, step, stray, least = self.reseeded or (None, None, None, None)
            if parts is not pt or step != s.step:    # not the set the reseeding's pass audited
                first, counts = P.audit(pt.x, pt.cell, m.bary, m.n_own_cells, AUDIT_TOL)
                stray = None if first < 0 else (int(pt.pid[first]), pt.x[first], int(pt.cell[first]))
                least = fewest(counts)
            pmin = self.pc["min_per_subelement"]
            if stray is not None:
                pid, x, cell = stray
                where = (f"outside its cell {int(m.cell_gid[cell])}"
                         if 0 <= cell < m.n_own_cells else "in a cell this rank does not own")
                msg = f"particle {pid} at {point_str(x, '.6g')} is {where} (rank {comm.rank})"
            elif least is not None and least[0] < pmin:
                n, j, k = least
                msg = (f"sub-element {k} of mesh cell {int(m.cell_gid[j])} near "
                       f"{point_str(m.points[m.cells[j]].mean(axis=0))} holds "
                       f"{n} particle(s) after reseeding "
                       f"(particles.min_per_subelement = {pmin})")
        msgs = comm.allgather(msg)
        problem = next((q for q in msgs if q is not None), None)
        finite = np.isfinite(c)
        cmax = comm.allreduce(float(c[finite].max()) if finite.any() else 0.0, op=MPI.MAX)
        cmean = comm.allreduce(float(c[finite].sum()), op=MPI.SUM) / m.n_cells
        alive, expected = self.balance(s)
        if problem is None and alive != expected:
            problem = (f"the particle balance is broken: {alive} alive, but seeded {s.seeded} - "
                       f"outflow {s.outflow} - deleted {s.deleted} = {expected}")
        return problem, cmax, cmean, alive
