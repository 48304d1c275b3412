"""Helpers shared by the tests that run our exports through PyMFEM (test_export_mfem,
test_pipeline): an independent (scipy) evaluation of NURBS surfaces, their area by Gauss
quadrature, MFEM's integrated area, and a Laplace-Beltrami (+ mass) solve in MFEM."""

from __future__ import annotations

import math

import numpy as np

import mfem.ser as mfem

from aortaiga.splines import NURBS


def basis_matrix(U, p: int, periodic: bool, x, nu: int = 0) -> np.ndarray:
    """(M, n_functions) B-spline basis (or its nu-th derivative) by scipy (an independent
    reference); a periodic direction folds the p wrapped functions onto the first p."""
    from scipy.interpolate import BSpline

    U = np.asarray(U)
    n = U.size - p - 1
    x = np.asarray(x, dtype=np.float64)
    if periodic:  # wrap into [U[p], U[n]): U[n] is the seam, i.e. U[p]
        x = U[p] + np.mod(x - U[p], U[n] - U[p])
    B = BSpline(U, np.eye(n), p, extrapolate=False)(x, nu=nu)
    B = np.nan_to_num(B)
    if periodic:
        B[:, :p] += B[:, n - p :]
        B = B[:, : n - p]
    return B


def eval_surface(spline: NURBS, u, v, d: int = 0):
    """Points (d=0) or (S, S_u, S_v) (d=1) of a surface, by scipy's basis."""
    (U, V), (p, q) = spline.knots, spline.degrees
    per = spline.periodic
    Nu = [basis_matrix(U, p, per[0], u, k) for k in range(d + 1)]
    Nv = [basis_matrix(V, q, per[1], v, k) for k in range(d + 1)]
    nu, nv = Nu[0].shape[1], Nv[0].shape[1]
    w = np.asarray(spline.weights)[:nu, :nv]
    h = np.concatenate([np.asarray(spline.control_points)[:nu, :nv] * w[..., None], w[..., None]], -1)
    H = np.einsum("mi,mj,ijk->mk", Nu[0], Nv[0], h)
    S = H[:, :3] / H[:, 3:]
    if d == 0:
        return S
    Hu = np.einsum("mi,mj,ijk->mk", Nu[1], Nv[0], h)
    Hv = np.einsum("mi,mj,ijk->mk", Nu[0], Nv[1], h)
    Su = (Hu[:, :3] - Hu[:, 3:] * S) / H[:, 3:]
    Sv = (Hv[:, :3] - Hv[:, 3:] * S) / H[:, 3:]
    return S, Su, Sv


def gauss_area(spline: NURBS, n_gauss: int = 12) -> float:
    """Area by tensor Gauss-Legendre on every knot span of the spline (our evaluation)."""
    g, gw = np.polynomial.legendre.leggauss(n_gauss)
    nodes, weights = [], []
    for k in range(2):
        U = np.asarray(spline.knots[k])
        p, n = spline.degrees[k], spline.shape[k]
        br = np.unique(U[p : n + 1])
        a, b = br[:-1, None], br[1:, None]
        nodes.append(((a + b) / 2 + (b - a) / 2 * g).ravel())
        weights.append(((b - a) / 2 * gw).ravel())
    UU, VV = np.meshgrid(nodes[0], nodes[1], indexing="ij")
    _, Su, Sv = eval_surface(spline, UU.ravel(), VV.ravel(), 1)
    J = np.linalg.norm(np.cross(Su, Sv), axis=1)
    return float(J @ np.outer(weights[0], weights[1]).ravel())


def mfem_area(mesh, order: int = 24) -> float:
    a = 0.0
    for e in range(mesh.GetNE()):
        T = mesh.GetElementTransformation(e)
        ir = mfem.IntRules.Get(mesh.GetElementBaseGeometry(e), order)
        for i in range(ir.GetNPoints()):
            ip = ir.IntPoint(i)
            T.SetIntPoint(ip)
            a += ip.weight * T.Weight()
    return a


def solve_laplace_beltrami(mesh, p: int, rhs, dirichlet: bool, mass: float = 0.0):
    """-Lap_G u + mass u = rhs on the NURBS space of degree p of the mesh; returns (x, fes, b)."""
    fec = mfem.NURBSFECollection(p)
    fes = mfem.FiniteElementSpace(mesh, fec)
    tdof = mfem.intArray()
    if dirichlet:
        ess = mfem.intArray([1] * mesh.bdr_attributes.Max())
        fes.GetEssentialTrueDofs(ess, tdof)
    b = mfem.LinearForm(fes)
    b.AddDomainIntegrator(mfem.DomainLFIntegrator(rhs))
    b.Assemble()
    x = mfem.GridFunction(fes)
    x.Assign(0.0)
    a = mfem.BilinearForm(fes)
    one = mfem.ConstantCoefficient(1.0)
    a.AddDomainIntegrator(mfem.DiffusionIntegrator(one))
    if mass:
        m = mfem.ConstantCoefficient(mass)
        a.AddDomainIntegrator(mfem.MassIntegrator(m))
    a.Assemble()
    A, B, X = mfem.OperatorPtr(), mfem.Vector(), mfem.Vector()
    a.FormLinearSystem(tdof, x, b, A, X, B)
    AA = mfem.OperatorHandle2SparseMatrix(A)
    prec = mfem.GSSmoother(AA)
    mfem.PCG(AA, prec, B, X, -1, 5000, 1e-30, 0.0)
    a.RecoverFEMSolution(X, b, x)
    return x, fes, b


# --- Poisson on a solid -------------------------------------------------------------------------
# u = sin(A x + 0.3) cos(B y) exp(C z), x in mm; -Lap u + u = (1 + A^2 + B^2 - C^2) u
_A, _B, _C = 0.02, 0.015, 0.01


def _poisson_coefficients():
    from mfem.ser import jit

    A, B, C = _A, _B, _C

    @jit.scalar
    def exact(x):
        return math.sin(A * x[0] + 0.3) * math.cos(B * x[1]) * math.exp(C * x[2])

    @jit.scalar
    def rhs(x):
        return (1 + A * A + B * B - C * C) * math.sin(A * x[0] + 0.3) * math.cos(B * x[1]) * math.exp(C * x[2])

    @jit.vector(shape=(3,))
    def grad(x):
        s, c, e = math.sin(A * x[0] + 0.3), math.cos(B * x[1]), math.exp(C * x[2])
        return np.array([A * math.cos(A * x[0] + 0.3) * c * e, -B * s * math.sin(B * x[1]) * e, C * s * c * e])

    return exact, rhs, grad


def solve_neumann_poisson(mesh, p: int, coefficients, solver: str = "direct"):
    """-Lap u + u = f with du/dn = grad(u_exact) . n on the whole boundary, NURBS space of
    degree p; returns (L2 error, H1-seminorm error, dofs).

    ``solver="direct"``: scipy's sparse LU. ``"cg"``: MFEM's conjugate gradients with Jacobi
    (the system is SPD; the mass term keeps it to a few hundred iterations), to a residual
    1e-13 of the right-hand side's, far below the discretization error; for p = 3 and the
    larger meshes, where the LU's fill-in takes minutes and gigabytes."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    exact, rhs, grad = coefficients
    q = 2 * p + 3
    fes = mfem.FiniteElementSpace(mesh, mfem.NURBSFECollection(p))
    b = mfem.LinearForm(fes)
    dlf = mfem.DomainLFIntegrator(rhs)
    dlf.SetIntRule(mfem.IntRules.Get(mfem.Geometry.CUBE, q))
    b.AddDomainIntegrator(dlf)
    blf = mfem.BoundaryNormalLFIntegrator(grad)
    blf.SetIntRule(mfem.IntRules.Get(mfem.Geometry.SQUARE, q))
    b.AddBoundaryIntegrator(blf)
    b.Assemble()
    a = mfem.BilinearForm(fes)
    a.AddDomainIntegrator(mfem.DiffusionIntegrator(mfem.ConstantCoefficient(1.0)))
    a.AddDomainIntegrator(mfem.MassIntegrator(mfem.ConstantCoefficient(1.0)))
    a.Assemble()
    a.Finalize()
    K = a.SpMat()
    x = mfem.GridFunction(fes)
    if solver == "cg":
        x.Assign(0.0)
        jacobi = mfem.DSmoother(K)
        cg = mfem.CGSolver()
        cg.SetRelTol(1e-13)
        cg.SetAbsTol(0.0)
        cg.SetMaxIter(20000)
        cg.SetPreconditioner(jacobi)
        cg.SetOperator(K)
        cg.Mult(b, x)
        if not cg.GetConverged():
            raise RuntimeError(f"CG did not converge in {cg.GetNumIterations()} iterations")
    else:
        n = K.Height()
        M = sp.csr_matrix((K.GetDataArray().copy(), K.GetJArray().copy(), K.GetIArray().copy()), shape=(n, n))
        x.Assign(sla.spsolve(M.tocsc(), b.GetDataArray().copy()))
    irs = [mfem.IntRules.Get(i, q) for i in range(mfem.Geometry.NumGeom)]
    return x.ComputeL2Error(exact, irs), x.ComputeGradError(grad, irs), fes.GetTrueVSize()


def poisson_rates(solid, p: int, levels: int, folder, solver: str = "direct"):
    """L2 and H1 rates of :func:`solve_neumann_poisson` on a solid exported by us to MFEM and
    refined uniformly by MFEM (degree elevated by MFEM to p first)."""
    from aortaiga.iga.export import export

    mesh = mfem.Mesh(str(export(solid, "mfem", folder / "solid.mesh")), 1, 1)
    order = max(max(q.degrees) for q in solid.patches)
    if p > order:
        mesh.DegreeElevate(p - order)
    coefficients = _poisson_coefficients()
    errors = []
    for level in range(levels):
        if level:
            mesh.UniformRefinement()
        errors.append(solve_neumann_poisson(mesh, p, coefficients, solver)[:2])
    E = np.asarray(errors)
    return np.log2(E[:-1, 0] / E[1:, 0]), np.log2(E[:-1, 1] / E[1:, 1])


def coarse_refit(surface, p: int, n_u: int, n_v: int) -> NURBS:
    """The surface approximated in a coarse space (n_u periodic x n_v open functions, degree p)
    by least squares on a dense grid: the same shape with few elements, so that a convergence
    study on its solid starts coarse enough to be refined four times."""
    from aortaiga.splines.host import design_matrix_host, evaluate_host
    from aortaiga.splines.knots import open_uniform_knot_vector, uniform_periodic_knot_vector

    (u0, u1), (v0, v1) = surface.domain
    us, vs = np.linspace(u0, u1, 6 * n_u, endpoint=False), np.linspace(v0, v1, 6 * n_v)
    X = evaluate_host(surface, *np.meshgrid(us, vs, indexing="ij"))
    U, V = uniform_periodic_knot_vector(n_u, p), open_uniform_knot_vector(n_v, p)
    a = (us - u0) / (u1 - u0) * (U[-p - 1] - U[p]) + U[p]
    Bu = design_matrix_host(U, p, a, periodic=True)
    Bv = design_matrix_host(V, p, (vs - v0) / (v1 - v0))
    C = np.einsum("ia,abk->ibk", np.linalg.pinv(Bu), X)
    C = np.einsum("jb,ibk->ijk", np.linalg.pinv(Bv), C)
    return NURBS((U, V), np.concatenate([C, C[:p]], 0), (p, p), periodic=(True, False))


def phantom_aorta_solid(folder):
    """The demo's phantom aorta (MR, axial) written as DICOM under ``folder``, reconstructed,
    its surface refitted coarsely (quadratic, 8 x 8 functions: the arch kept, the branches'
    bumps smoothed) and built as an O-grid with one radial element: 72 elements for the whole
    thoracic aorta, coarse enough to be refined four or five times."""
    from aortaiga.iga.solid import SolidOptions, solid_lumen
    from aortaiga.imaging.phantom import write_phantom_series
    from aortaiga.pipeline import reconstruct

    write_phantom_series(folder / "dicom", modality="MR", orientation="axial", seed=0)
    surface = reconstruct(folder / "dicom", folder / "out", figures=False).surface
    return solid_lumen(coarse_refit(surface, 2, 8, 8), SolidOptions(radial_elements=1))
