"""pfem2mpi: fixed-mesh PFEM-2 (Idelsohn et al. 2013) for incompressible flow, on PETSc and MPI."""

__version__ = "0.1.0"
