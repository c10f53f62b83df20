"""The numerics of the ``static`` simulator (imported when a StaticSimulator is constructed).

Unknowns are the positions of the free nodes, flattened as ``3 node + axis`` (float64). The
forces are docs/physics.md's at zero velocity (every damping term and the regularised friction
vanish there):

    r(x, p) = f_el(x) + f_g + f_contact(x) - A_p x,    A_p = sum_c p_c A_c,
    A_c = k_c M L_c W  (kron I_3),

with ``L_c`` the graph Laplacian of cable c's intervals, ``W`` the barycentric via-point matrix
and ``M`` the force map (``W^+`` or ``W^T``). Elasticity, gravity and (for analytic SDFs)
contact derive from an energy ``E``; ``A_p`` is symmetric only for the transpose map, so for the
paper's pseudo-inverse map the cable force is a linear non-conservative load. The line search
therefore uses the merit ``E(x + a d) - E(x) + a d.A_p x + a^2 / 2 d.A_p d``: the energy change
plus the cables' exact work along the search line, which is the total potential energy
whenever one exists (docs/physics.md "Static equilibrium").
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from cablegrad.errors import MissingFrameworkError, SimulationError

logger = logging.getLogger(__name__)

# Levi-Civita symbol, for d cof(F) / dF.
_EPS = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_i, _j, _k], _EPS[_i, _k, _j] = 1.0, -1.0
_DIAG = np.arange(9)
# The 36 nonzero terms of d cof_kl / dF_KL = eps_kKb eps_lLd F_bd: (3k+l, 3K+L, sign, b, d).
_HJ = np.zeros((9, 9, 9))          # [3k+l, 3K+L, 3b+d] = eps_kKb eps_lLd
for _k in range(3):
    for _K in range(3):
        for _b in range(3):
            for _l in range(3):
                for _L in range(3):
                    for _d in range(3):
                        _HJ[3 * _k + _l, 3 * _K + _L, 3 * _b + _d] = (_EPS[_k, _K, _b]
                                                                      * _EPS[_l, _L, _d])
_HJ = _HJ.reshape(81, 9).T.copy()   # (9, 81): (b F) @ _HJ is the J-term of dP/dF
# Its 36 nonzeros (one per entry of dP/dF it touches): entry _HJ_DST of the flattened 9 x 9 gets
# _HJ_SIGN x (b F)[_HJ_SRC]; a gather, where the dense product did 20x the work (8 ms against
# about 2 ms for the Reach trunk's 10,368 elements).
_HJ_SRC, _HJ_DST = np.nonzero(_HJ)
_HJ_SIGN = _HJ[_HJ_SRC, _HJ_DST]


def neo_hookean(F: np.ndarray, mu: float, lam: float, alpha: float, hessian: bool,
                project: bool):
    """Energy density, first Piola stress and (optionally) dP/dF of the rest-stable
    Neo-Hookean model (Smith et al. 2018, docs/physics.md) for deformation gradients `F`
    ``(M, 3, 3)``.

    ``Psi = mu/2 (I_C - 3) - mu/2 log(I_C + 1) + lam/2 (J - alpha)^2``, whose derivative is
    docs/physics.md's ``P = mu (1 - 1/(I_C + 1)) F + lam (J - alpha) cof F``.

    **Returns:** ``(psi (M,), P (M, 3, 3), dPdF (M, 9, 9) or None, clipped)``: dP/dF in
    row-major ``3 k + l`` indexing; with `project`, each element's dP/dF with its negative
    eigenvalues set to zero (projected Newton), and `clipped` the number of elements changed.
    """
    Ic = np.einsum("mij,mij->m", F, F)
    cof = np.empty_like(F)
    cof[:, 0] = np.cross(F[:, 1], F[:, 2])
    cof[:, 1] = np.cross(F[:, 2], F[:, 0])
    cof[:, 2] = np.cross(F[:, 0], F[:, 1])
    J = np.einsum("mij,mij->m", F, cof) / 3.0
    psi = 0.5 * mu * (Ic - 3.0) - 0.5 * mu * np.log1p(Ic) + 0.5 * lam * (J - alpha) ** 2
    a = mu * (1.0 - 1.0 / (Ic + 1.0))
    b = lam * (J - alpha)
    P = a[:, None, None] * F + b[:, None, None] * cof
    if not hessian:
        return psi, P, None, 0
    M = len(F)
    f, g = F.reshape(M, 9), cof.reshape(M, 9)
    # d cof_kl / dF_KL = eps_kKb eps_lLd F_bd.
    c2 = np.sqrt(2.0 * mu) / (Ic + 1.0)
    fg = np.stack([c2[:, None] * f, math.sqrt(lam) * g], 2)                   # (M, 9, 2)
    D = np.matmul(fg, fg.transpose(0, 2, 1))
    D[:, _DIAG, _DIAG] += a[:, None]
    D.reshape(M, 81)[:, _HJ_DST] += (b[:, None] * f)[:, _HJ_SRC] * _HJ_SIGN
    clipped = 0
    if project:
        neg = _not_positive_definite(D, 1e-8 * mu)
        clipped = int(neg.sum())
        if clipped:
            w, Q = np.linalg.eigh(D[neg])
            D[neg] = np.einsum("mij,mj,mkj->mik", Q, np.clip(w, 0.0, None), Q)
    return psi, P, D, clipped


def _not_positive_definite(D: np.ndarray, shift: float) -> np.ndarray:
    """``(M,)`` True where ``D + shift I`` has no Cholesky factor: the elements worth an
    eigendecomposition. An element at a rigid rotation has exact zero eigenvalues that rounding
    makes about -1e-12 mu; `shift` leaves those alone (clipping them would change nothing). Uses
    PyTorch's per-matrix ``cholesky_ex`` (six times faster than eigendecomposing every element)
    where PyTorch is installed, else numpy's eigenvalues."""
    try:
        import torch
    except ImportError:
        return np.linalg.eigvalsh(D)[:, 0] < -shift
    shifted = torch.from_numpy(D + shift * np.eye(9))
    return torch.linalg.cholesky_ex(shifted)[1].numpy() > 0


@dataclass
class Solution:
    """One equilibrium: the free unknowns and the load it holds, with the solve's report."""

    x: np.ndarray                 # (N, 3) positions
    p: np.ndarray                 # (C,) pull ratios
    iterations: int
    load_steps: int
    residual: float               # ||r|| / reference load
    cache: dict = field(default_factory=dict, repr=False)
    warm_start: np.ndarray | None = None   # pull ratios of the equilibrium it started from
    linear: dict = field(default_factory=dict)   # LinearSolves.stats() of the solve


class Factor:
    """A sparse LU of a Newton matrix in the fill-reducing order, solving in free-dof order.

    :meth:`solve` checks ``|K d - b| <= 1e-8 |b|``; a factor without partial pivoting that
    fails it (a tiny pivot of an indefinite matrix) raises :class:`InaccurateSolve`."""

    def __init__(self, lu, Kn, order):
        self.lu, self.Kn, self.order = lu, Kn, order

    def solve(self, b, trans: str = "N"):
        bn = np.empty_like(b)
        bn[self.order] = b
        dn = self.lu.solve(np.ascontiguousarray(bn), trans=trans)
        Kop = self.Kn.T if trans == "T" else self.Kn
        err = np.linalg.norm(Kop @ dn - bn, axis=0)
        if np.any(~np.isfinite(dn)) or np.any(err > 1e-8 * np.linalg.norm(bn, axis=0)):
            raise InaccurateSolve(f"sparse solve residual {float(np.max(err)):.3g}")
        return dn[self.order]


class InaccurateSolve(RuntimeError):
    """A factorisation whose solve misses its residual test (a fallback is due)."""


class PardisoPool:
    """Intel MKL PARDISO solvers (through pypardiso) for the one pattern of a scene's Newton
    matrices, each analysed (ordering, symbolic factorisation: phase 11) once and then only
    refactorised numerically (phase 22). A :class:`PardisoLU` holds one solver while it
    lives; the pool keeps the released ones for the next factorisation.

    pypardiso's public API runs the analysis again with every factorisation; the phases are
    called through its ``set_phase`` and ``_call_pardiso`` (pinned: pypardiso 0.4)."""

    def __init__(self):
        import threading

        import pypardiso  # noqa: F401  (raises ImportError where it is not installed)

        self._idle, self._lock = [], threading.Lock()

    def acquire(self, A):
        with self._lock:
            if self._idle:
                return self._idle.pop()
        import os

        import pypardiso

        solver = pypardiso.PyPardisoSolver(mtype=11)
        # Where ctypes cannot find mkl_rt (a virtual environment), each new solver searches
        # the whole of sys.prefix for it (about 40 ms a solver here); its own variable makes
        # the later ones load the library the first one found.
        os.environ.setdefault("PYPARDISO_MKL_RT", solver.libmkl._name)
        solver.set_phase(11)
        solver._call_pardiso(A, np.zeros((A.shape[0], 1)))
        return solver

    def release(self, solver):
        with self._lock:
            if len(self._idle) < 4:
                self._idle.append(solver)
                return
        solver.free_memory(everything=True)


class PardisoLU:
    """PARDISO's LU of one :meth:`StaticFEM.newton_matrix` `Kn`, with SuperLU's ``solve(b,
    trans)``. The CSC arrays of `Kn` are the CSR arrays of ``Kn^T``, which is what PARDISO
    factors (no conversion); ``Kn x = b`` is then its transposed solve."""

    def __init__(self, pool: PardisoPool, Kn):
        import threading
        import weakref

        self.A = sp.csr_matrix((Kn.data, Kn.indices, Kn.indptr), shape=Kn.shape)
        self.solver = pool.acquire(self.A)
        self._lock = threading.Lock()
        weakref.finalize(self, pool.release, self.solver)
        self.solver.set_phase(22)
        self.solver._call_pardiso(self.A, np.zeros((Kn.shape[0], 1)))

    def solve(self, b, trans: str = "N"):
        with self._lock:
            self.solver.set_iparm(12, 2 if trans == "N" else 0)
            self.solver.set_phase(33)
            return self.solver._call_pardiso(self.A, np.asfortranarray(b, dtype=np.float64))


class LinearSolves:
    """The Newton systems of one equilibrium solve, with factorisations reused.

    Each system ``K d = b`` is first solved by GMRES on the new ``K`` preconditioned by the
    last factorisation (a neighbouring iterate's, or the warm start's), to the residual test
    of :meth:`Factor.solve` (``|K d - b| <= 1e-8 |b|``); only where that takes more than
    `max_krylov` preconditioned iterations is ``K`` factorised afresh. The directions are
    those of a fresh factorisation to the same test, so Newton's iterates and convergence are
    unchanged; a Newton matrix changes little between iterations near an equilibrium, and a
    factorisation costs about 25 GMRES iterations (docs/physics.md "Static equilibrium",
    linear algebra).

    **Arguments:** the :class:`StaticFEM` and optionally a :class:`Factor` to start from.
    """

    max_krylov = 6
    #: GMRES is tried only once the right-hand side (the residual force) has fallen below this
    #: fraction of the one the factorisation was made for: in Newton's quadratic phase, where
    #: the iterates, and so the matrices, barely move (earlier, most attempts fail).
    krylov_below = 0.1

    def __init__(self, model, factor: Factor | None = None, rtol: float = 1e-8):
        self.model, self.factor, self.rtol = model, factor, rtol
        self.factor_rhs = math.inf if factor is None else None   # None: always try GMRES
        self.factorisations = self.krylov_solves = self.krylov_iterations = 0

    def solve(self, Kn, b, trans: str = "N"):
        """``K^-1 b`` (``K^-T b`` with `trans` "T") in free-dof order for the
        :meth:`StaticFEM.newton_matrix` `Kn`; `b` ``(n,)`` or ``(n, R)``.
        **Raises:** RuntimeError where `Kn` is singular."""
        bnorm = float(np.linalg.norm(b))
        if self.factor is not None and (self.factor_rhs is None
                                        or bnorm <= self.krylov_below * self.factor_rhs):
            d = self._krylov(Kn, b, trans)
            if d is not None:
                return d
        self.factor_rhs = bnorm
        fac, d = self.model.factor_and_solve(Kn, b, trans)
        if self.rtol < 1e-8:     # the factor's own check is 1e-8: refine towards the test
            refined = self._krylov(Kn, b, trans, factor=fac, start=d)
            d = d if refined is None else refined
        self.factor = fac
        self.factorisations += 1
        return d

    def _krylov(self, Kn, b, trans, factor=None, start=None):
        """GMRES on `Kn` (or its transpose) preconditioned by `factor` (default: the last),
        column by column; None where a column misses the residual test."""
        factor = factor or self.factor
        order, lu = factor.order, factor.lu
        bn = np.empty_like(b)
        bn[order] = b
        A = Kn.T.tocsr() if trans == "T" else Kn
        precond = spla.LinearOperator(Kn.shape, matvec=lambda v: lu.solve(v, trans=trans),
                                      dtype=np.float64)
        cols = bn.reshape(len(bn), -1)
        x0 = None
        if start is not None:
            x0 = np.empty_like(start)
            x0[order] = start
            x0 = x0.reshape(len(bn), -1)
        out = np.empty_like(cols)
        its = [0]

        def count(_):
            its[0] += 1

        for j in range(cols.shape[1]):
            bj = cols[:, j]
            bnorm = float(np.linalg.norm(bj))
            if bnorm == 0.0:
                out[:, j] = 0.0
                continue
            guess = lu.solve(bj, trans=trans) if x0 is None else x0[:, j]
            dj, _ = spla.gmres(A, bj, x0=guess, rtol=0.2 * self.rtol, atol=0.0, M=precond,
                               restart=self.max_krylov, maxiter=1, callback=count,
                               callback_type="pr_norm")
            err = float(np.linalg.norm(A @ dj - bj))
            if not (np.all(np.isfinite(dj)) and err <= self.rtol * bnorm):
                self.krylov_iterations += its[0]
                return None
            out[:, j] = dj
        self.krylov_iterations += its[0]
        self.krylov_solves += 1
        return out.reshape(bn.shape)[order]

    def stats(self) -> dict:
        return {"factorisations": self.factorisations, "krylov_solves": self.krylov_solves,
                "krylov_iterations": self.krylov_iterations}


class StaticFEM:
    """Every constant of a scene's static problem, and the solver.

    **Arguments:** the scene and the options of
    :class:`cablegrad.backends.static_fem.StaticOptions`.

    Holds nothing about an evaluation: :meth:`solve` returns a :class:`Solution`, and the
    adjoint works on what it is given.
    """

    def __init__(self, scene, options):
        self.scene = scene
        self.options = options
        mesh, mat = scene.robot, scene.material
        X0, tets = mesh.nodes.astype(np.float64), mesh.tets.astype(np.int64)
        self.X0, self.tets = X0, tets
        self.N, self.M = len(X0), len(tets)
        Dm = np.transpose(X0[tets[:, 1:]] - X0[tets[:, :1]], (0, 2, 1))
        Dminv = np.linalg.inv(Dm)
        self.B = np.concatenate([-Dminv.sum(1, keepdims=True), Dminv], 1)     # (M, 4, 3)
        self.V = np.asarray(mesh.rest_volumes, dtype=np.float64)
        self.mu, self.lam = float(mat.mu), float(mat.lam)
        self.alpha = 1.0 + self.mu / self.lam - self.mu / (4.0 * self.lam)
        free = ~np.asarray(scene.fixed_mask, bool)
        self.free_nodes = free
        self.free_dofs = np.repeat(free, 3)
        self.nfree = int(self.free_dofs.sum())
        dof_to_free = np.full(3 * self.N, -1, np.int64)
        dof_to_free[self.free_dofs] = np.arange(self.nfree)
        self.dof_to_free = dof_to_free
        g = np.asarray(scene.simulation.gravity, dtype=np.float64)
        m = scene.node_masses()
        self.f_gravity = (m[:, None] * g[None, :] * free[:, None]).reshape(-1)[self.free_dofs]
        self.mass_free = np.repeat(np.asarray(m, dtype=np.float64), 3)[self.free_dofs]
        # The force a unit strain of a mean element makes, times sqrt(unknowns): the scale of
        # rounding errors in the residual.
        self.force_scale = self.mu * float(np.mean(self.V)) ** (2 / 3) * math.sqrt(self.nfree)
        self._build_assembly()
        self._build_cables(scene)
        self._build_pattern()
        self.contacts = [o for o in scene.objects if o.contact.enabled]
        self._torch_contacts = None
        self._pardiso = None
        # Newton iterations without halving |r| before the solve switches to pseudo-transient
        # continuation (newton); 12 leaves the Reach trunk's 28-iteration solve from rest
        # untouched.
        self.stall_window = 12

    # --- constants -----------------------------------------------------------------------
    def _build_assembly(self):
        """The element-to-matrix scatter, computed once: the dof map ``G`` of each element
        (``vec F = G x_e``, so its Hessian is ``V G^T dP/dF G``) and the slot in the CSR data of
        the free-dof Hessian of each of the 144 entries per element (-1: a fixed dof)."""
        G = np.zeros((self.M, 9, 12))
        for k in range(3):
            for l in range(3):
                G[:, 3 * k + l, k::3] = self.B[:, :, l]
        self._G = G
        edofs = (3 * self.tets[:, :, None] + np.arange(3)).reshape(self.M, 12)
        self._node_dof = edofs
        fe = self.dof_to_free[edofs]                                          # (M, 12)
        rows = np.repeat(fe, 12, axis=1).reshape(-1)
        cols = np.tile(fe, (1, 12)).reshape(-1)
        self._keep = (rows >= 0) & (cols >= 0)
        self._elem_rc = (rows[self._keep], cols[self._keep])

    def _build_pattern(self):
        """The one sparsity pattern of every Newton matrix (elements, every cable's block,
        whatever p is, and the nodes' diagonal blocks that contact adds), in a fill-reducing
        order computed once from the pattern alone (COLAMD), and the slot of every
        contribution in its CSC data: each Newton matrix is assembled by ``bincount`` into a
        fixed array, with no sparse sums or conversions, and factored without reordering."""
        n = self.nfree
        coo = [sp.coo_matrix(A) for A in self.A_ff]
        r_all = np.concatenate([self._elem_rc[0]] + [c.row for c in coo])
        c_all = np.concatenate([self._elem_rc[1]] + [c.col for c in coo])
        # The fill-reducing order: structural, so any values with this pattern give it.
        probe = sp.csc_matrix((np.ones(len(r_all)), (r_all, c_all)), shape=(n, n))
        probe = probe + sp.identity(n, format="csc") * (probe.sum(0).max() + 1.0)
        order = spla.splu(probe.tocsc(), permc_spec="COLAMD").perm_c          # old -> new
        self._order = np.asarray(order, dtype=np.int64)
        key_of = lambda r, c: order[c] * n + order[r]                          # noqa: E731
        keys = np.unique(key_of(r_all, c_all))
        cols_new, rows_new = np.divmod(keys, n)
        self._indices = rows_new.astype(np.int32)
        self._indptr = np.searchsorted(cols_new, np.arange(n + 1)).astype(np.int32)
        self._nnz = len(keys)
        self._slot = np.searchsorted(keys, key_of(*self._elem_rc))
        self._slot_all = np.full(len(self._keep), len(keys), np.int64)
        self._slot_all[self._keep] = self._slot
        self._cable_data = []
        for c in coo:
            self._cable_data.append(np.bincount(np.searchsorted(keys, key_of(c.row, c.col)),
                                                weights=c.data, minlength=self._nnz))
        node_dofs = self.dof_to_free.reshape(self.N, 3)
        rr = np.repeat(node_dofs, 3, axis=1).reshape(self.N, 3, 3)
        cc = np.tile(node_dofs, (1, 3)).reshape(self.N, 3, 3)
        ok = (rr >= 0) & (cc >= 0)
        slots = np.full((self.N, 3, 3), -1, np.int64)
        slots[ok] = np.searchsorted(keys, key_of(rr[ok], cc[ok]))
        self._node_slot = slots

    def _build_cables(self, scene):
        cm = scene.cable_model
        self.num_cables = scene.num_cables
        W, Mmap = cm.W(), cm.force_map()
        H = cm.num_vias
        I3 = sp.identity(3, format="csr")
        self.A_full, self.A_ff = [], []
        for c in range(self.num_cables):
            sel = cm.interval_cable == c
            ia, ib = cm.interval_a[sel], cm.interval_b[sel]
            ones = np.ones(len(ia))
            D = sp.csr_matrix((np.concatenate([-ones, ones]),
                               (np.concatenate([np.arange(len(ia))] * 2),
                                np.concatenate([ia, ib]))), shape=(len(ia), H))
            L = (D.T @ D) * float(cm.stiffness[c])
            A = sp.kron(sp.csr_matrix(Mmap @ L @ W), I3, format="csr")        # (3N, 3N)
            A_rows = A[self.free_dofs]
            self.A_full.append(A_rows.tocsr())                                # (nfree, 3N)
            self.A_ff.append(A_rows[:, self.free_dofs].tocsr())               # (nfree, nfree)

    def cable_matrix(self, p):
        """``A_p`` restricted to the free dofs, rows and columns."""
        out = sp.csr_matrix((self.nfree, self.nfree))
        for c, pc in enumerate(p):
            if pc:
                out = out + float(pc) * self.A_ff[c]
        return out

    def cable_force_columns(self, x):
        """``(nfree, C)``: column c is ``A_c x`` on the free rows (so ``-A_p x = -cols @ p``)."""
        xf = x.reshape(-1)
        if not self.num_cables:
            return np.zeros((self.nfree, 0))
        return np.stack([A @ xf for A in self.A_full], 1)

    # --- contact -------------------------------------------------------------------------
    def _contact_objects(self):
        if self._torch_contacts is None:
            try:
                import torch

                from cablegrad.backends._torch_fem_impl import ContactObject
            except ImportError as exc:
                raise MissingFrameworkError(
                    f"the static simulator evaluates contact with the torch simulator's SDFs, "
                    f"which need PyTorch ({exc}); install it with `pip install "
                    f"'cablegrad[torch]'`") from exc
            self._torch_contacts = [ContactObject(o, torch.float64, torch.device("cpu"))
                                    for o in self.contacts]
        return self._torch_contacts

    def clearance(self, x) -> np.ndarray:
        """``(N,)`` a lower bound of each node's distance to the nearest contact object's
        margin surface (0 inside): 0.9 x the SDF for the analytic shapes (the ellipsoid's is
        first-order), and for a sampled SDF outside its grid the distance to the grid's box,
        which contains the object."""
        import torch

        xt = torch.as_tensor(x, dtype=torch.float64)
        out = np.full(len(x), np.inf)
        for obj in self._contact_objects():
            with torch.no_grad():
                phi = obj.sdf(xt)[0].numpy() - obj.margin
            if obj.kind == "grid":
                lo = obj.origin.numpy()
                hi = lo + (np.asarray(obj.grid_shape) - 1) * obj.spacing
                box = np.linalg.norm(np.maximum(np.maximum(lo - x, x - hi), 0.0), axis=1)
                phi = np.where(np.isfinite(phi), phi, box - obj.margin)
            out = np.minimum(out, 0.9 * np.maximum(phi, 0.0))
        return out

    def contact(self, x, jacobian: bool):
        """Contact energy (``k pen^2 / 2`` summed), forces ``(N, 3)`` and, with `jacobian`,
        the nodes in contact and their ``(n, 3, 3)`` force Jacobians ``d f_i / d x_i``."""
        if not self.contacts:
            return 0.0, None, None
        import torch

        objs = self._contact_objects()
        xt = torch.as_tensor(x, dtype=torch.float64)
        energy, force = 0.0, np.zeros_like(x)
        nodes, jac = [], []
        for obj in objs:
            with torch.no_grad():
                sdf, _ = obj.sdf(xt)
                phi = (sdf - obj.margin).numpy()
            hit = np.flatnonzero((phi < 0) & self.free_nodes)
            if not len(hit):
                continue
            energy += 0.5 * obj.stiffness * float(np.sum(phi[hit] ** 2))
            xh = xt[hit].clone().requires_grad_(jacobian)
            with torch.enable_grad():
                fh = obj.force(xh, torch.zeros_like(xh))
                if jacobian:
                    rows = [torch.autograd.grad(fh[:, k].sum(), xh, retain_graph=k < 2)[0]
                            for k in range(3)]
                    jac.append(torch.stack(rows, 1).numpy())                 # [i, k, l]
                    nodes.append(hit)
            np.add.at(force, hit, fh.detach().numpy())
        if jacobian and nodes:
            return energy, force, (np.concatenate(nodes), np.concatenate(jac))
        return energy, force, (np.zeros(0, np.int64), np.zeros((0, 3, 3))) if jacobian else None

    # --- energy, forces, Hessian ---------------------------------------------------------
    def deformation_gradients(self, x):
        u = x[self.tets] - self.X0[self.tets]                                 # (M, 4, 3)
        return np.matmul(u.transpose(0, 2, 1), self.B) + np.eye(3)

    def conservative_energy(self, x, load: float = 1.0) -> float:
        """Elastic + `load` x gravity + contact energy (J) at positions `x` ``(N, 3)``."""
        psi, _, _, _ = neo_hookean(self.deformation_gradients(x), self.mu, self.lam,
                                   self.alpha, False, False)
        e = float(self.V @ psi) - load * float(self.f_gravity @ x.reshape(-1)[self.free_dofs])
        if self.contacts:
            e += self.contact(x, False)[0]
        return e

    def energy_and_residual(self, x, p, load: float = 1.0):
        """``(conservative_energy, residual)`` at `x` from one evaluation of the deformation
        gradients and the contact (what a line-search trial needs)."""
        psi, P, _, _ = neo_hookean(self.deformation_gradients(x), self.mu, self.lam,
                                   self.alpha, False, False)
        e = float(self.V @ psi) - load * float(self.f_gravity @ x.reshape(-1)[self.free_dofs])
        contact_force = None
        if self.contacts:
            ce, contact_force, _ = self.contact(x, False)
            e += ce
        return e, self._forces(x, P, p, load, contact_force)

    def residual(self, x, p, load: float = 1.0):
        """Free-dof forces ``r`` (N): elastic + `load` (gravity - cables) + contact."""
        F = self.deformation_gradients(x)
        _, P, _, _ = neo_hookean(F, self.mu, self.lam, self.alpha, False, False)
        return self._forces(x, P, p, load)

    def _forces(self, x, P, p, load, contact_force=None):
        """The free-dof forces from first Piola stresses `P`; `contact_force` ``(N, 3)`` where
        the caller has it already (None: evaluated here)."""
        fe = -self.V[:, None, None] * np.matmul(self.B, P.transpose(0, 2, 1))  # (M, 4, 3)
        f = np.bincount(self._node_dof.reshape(-1), weights=fe.reshape(-1),
                        minlength=3 * self.N).reshape(self.N, 3)
        if self.contacts:
            f = f + (self.contact(x, False)[1] if contact_force is None else contact_force)
        r = f.reshape(-1)[self.free_dofs] + load * self.f_gravity
        if self.num_cables:
            r = r - load * (self.cable_force_columns(x) @ p)
        return r

    def stiffness(self, x, p, load: float = 1.0, project: bool = False):
        """``(r, K, clipped)``: the free-dof forces and ``K = -dr/dx`` (CSC, free-dof order),
        element (and contact) blocks projected to PSD with `project`; with `project` False,
        the exact Jacobian. (The solver works on :meth:`newton_matrix`, the same matrix in the
        fill-reducing order.)"""
        r, Kn, clipped = self.newton_matrix(x, p, load, project)
        return r, Kn[self._order][:, self._order].tocsc(), clipped

    def newton_matrix(self, x, p, load: float = 1.0, project: bool = False,
                      forces: bool = True):
        """:meth:`stiffness` with ``K`` symmetrically permuted to the fill-reducing order
        (``K_new[order[i], order[j]] = K[i, j]``), assembled into the fixed CSC pattern
        (``r`` None where `forces` is False: the Newton iteration has it already)."""
        F = self.deformation_gradients(x)
        _, P, D, clipped = neo_hookean(F, self.mu, self.lam, self.alpha, True, project)
        # Contact once per call: its forces enter r, its Jacobians K.
        contact_force, (nodes, jac) = self.contact(x, True)[1:] if self.contacts else \
            (None, (None, None))
        r = self._forces(x, P, p, load, contact_force) if forces else None
        G = self._G
        He = np.matmul(np.matmul(G.transpose(0, 2, 1), self.V[:, None, None] * D), G)
        # Entries of fixed dofs go to the extra last bin (cheaper than masking them out).
        data = np.bincount(self._slot_all, weights=He.reshape(-1),
                           minlength=self._nnz + 1)[:self._nnz]
        for c, pc in enumerate(p):
            if pc:
                data += (load * float(pc)) * self._cable_data[c]
        if self.contacts and len(nodes):
            blocks = -jac
            if project:
                sym = 0.5 * (blocks + np.transpose(blocks, (0, 2, 1)))
                w, Q = np.linalg.eigh(sym)
                blocks = np.einsum("nij,nj,nkj->nik", Q, np.clip(w, 0.0, None), Q)
            np.add.at(data, self._node_slot[nodes].reshape(-1), blocks.reshape(-1))
        K = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.nfree, self.nfree))
        return r, K, clipped

    def factorize(self, Kn, solver: str | None = None):
        """A factorisation of the :meth:`newton_matrix` `Kn` by `solver` (default: the
        configured one), as a :class:`Factor` that solves in free-dof order."""
        solver = solver or self.options.solver
        if solver == "superlu-symmetric":
            # The fixed fill-reducing order, diagonal pivots: no ordering or pivot search per
            # factorisation (Newton matrices of a stable pose are nearly symmetric and
            # positive definite). Factor.solve checks the residual of every solve.
            lu = spla.splu(Kn, permc_spec="NATURAL", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
        elif solver == "pardiso":
            if self._pardiso is None:
                try:
                    self._pardiso = PardisoPool()
                except ImportError as exc:
                    raise MissingFrameworkError(
                        f"solver = \"pardiso\" needs pypardiso ({exc}); install it with `pip "
                        f"install 'cablegrad[pardiso]'`, or choose solver = "
                        f"\"superlu-symmetric\"") from exc
            lu = PardisoLU(self._pardiso, Kn)
        else:
            lu = spla.splu(Kn, permc_spec="COLAMD")
        return Factor(lu, Kn, self._order)

    def factor_and_solve(self, Kn, b, trans: str = "N"):
        """``(factor, K^-1 b)`` (or ``K^-T b``) by the configured solver, falling back to
        SuperLU with partial pivoting where a diagonal-pivot factor is singular or its solve
        misses the residual test. **Raises:** RuntimeError where that fails too (singular)."""
        try:
            fac = self.factorize(Kn)
            return fac, fac.solve(b, trans)
        except RuntimeError:            # singular pivot, or InaccurateSolve
            if self.options.solver == "superlu":
                raise
        fac = self.factorize(Kn, "superlu")
        return fac, fac.solve(b, trans)

    # --- Newton --------------------------------------------------------------------------
    def reference_force(self, p) -> float:
        """The load the residual is measured against: the gravity load's norm (with gravity
        off, the residual at the rest shape)."""
        g = float(np.linalg.norm(self.f_gravity))
        return g if g > 0 else float(np.linalg.norm(self.residual(self.X0, p)))

    def newton(self, x, p, load: float, tol: float, merit: str = "energy",
               max_iterations: int | None = None, linear: LinearSolves | None = None):
        """Newton with a backtracking line search from `x` for the load (`load` gravity, pull
        ratios `load p`).

        `merit` ``"energy"``: Armijo on the line merit of the module docstring, which is the
        total potential energy where one exists. Option ``projection = "fallback"``: each
        iteration tries the exact Jacobian and, where its direction does not descend the merit
        or no step along it is acceptable, redoes the iteration with element and contact
        Hessians projected to PSD (projected Newton); ``"always"``: projected throughout
        (linear convergence wherever the projection is active at the equilibrium). Gives up
        where the best ``|r|`` has not halved in ``stall_window`` iterations: under the pinv
        map the cable load is not conservative, the symmetric part of ``K`` can be indefinite
        while ``K`` is regular, and then the line merit no longer ranks Newton steps
        (docs/physics.md "Static equilibrium", stalls).

        `merit` ``"residual"``: Armijo on ``|r|^2 / 2`` along the exact Newton direction (its
        slope there is ``-|r|^2``, a descent direction whatever the symmetry of ``K``); the
        projected Jacobian only where the exact one is singular. For the continuation steps of
        :meth:`solve`, which start near the equilibrium sought.

        `linear`: the :class:`LinearSolves` to solve the Newton systems with (reusing its
        factorisation; a new one where None).

        **Returns:** ``(x, converged, iterations, residual norm)``.
        """
        opts = self.options
        linear = linear or LinearSolves(self)
        max_iterations = max_iterations or opts.max_iterations
        p = np.asarray(p, dtype=np.float64)
        x = x.copy()
        if merit == "energy":
            E, r = self.energy_and_residual(x, p, load)
        else:
            E, r = None, self.residual(x, p, load)
        rn = float(np.linalg.norm(r))
        best, best_it = rn, 0
        projections = (True,) if opts.projection == "always" else (False, True)
        for it in range(max_iterations):
            if rn <= tol:
                return x, True, it, rn
            if merit == "energy" and it - best_it >= self.stall_window:
                return x, False, it, rn
            step = None
            for project in projections:
                if merit == "energy":
                    step = self._line_search(x, r, rn, E, p, load, project, linear)
                else:
                    step = self._residual_line_search(x, r, rn, p, load, project, linear)
                if step is not None:
                    break
            if step is None:
                return x, False, it + 1, rn
            x, r, rn, E = step
            logger.debug("newton (%s) %d load %.4g |r| %.3g", merit, it, load, rn)
            if rn <= 0.5 * best:
                best, best_it = rn, it + 1
        return x, rn <= tol, max_iterations, rn

    def _residual_line_search(self, x, r, rn, p, load, project, linear=None):
        """One Newton direction and a backtracking (Armijo) search on ``|r|^2 / 2``.
        **Returns:** ``(x, r, |r|, None)`` after the accepted step, or None."""
        Kn = self.newton_matrix(x, p, load, project=project, forces=False)[1]
        try:
            d = (linear or LinearSolves(self)).solve(Kn, r)
        except RuntimeError:            # singular
            return None
        if not np.all(np.isfinite(d)):
            return None
        if self.contacts:
            d = self._cap_contact_step(x, d)
        xf = x.reshape(-1)
        a = 1.0
        for _ in range(30):
            xn = xf.copy()
            xn[self.free_dofs] += a * d
            xn = xn.reshape(-1, 3)
            rnew = self.residual(xn, p, load)
            rn_new = float(np.linalg.norm(rnew))
            if rn_new <= (1.0 - 1e-4 * a) * rn:
                return xn, rnew, rn_new, None
            a *= 0.5
        return None

    def _cap_contact_step(self, x, d):
        """`d` scaled so that no node moves further than its clearance to the objects plus
        contact_step: a Newton step may jump through a thin object and settle on its far side,
        and with this cap none goes deeper than contact_step into an object (the direction
        keeps its descent; nodes far from every object are not held back)."""
        move = np.zeros(self.N)
        move[self.free_nodes] = np.sqrt((d.reshape(-1, 3) ** 2).sum(1))
        allowed = self.options.contact_step + self.clearance(x)
        over = move > allowed
        if over.any():
            d = d * float(np.min(allowed[over] / move[over]))
        return d

    def _line_search(self, x, r, rn, E, p, load, project, linear=None):
        """One Newton direction (projected or exact) and a backtracking (Armijo) search on the
        merit of the module docstring. **Returns:** ``(x, r, |r|, E)`` after the accepted step,
        or None (no descent direction, or no acceptable step)."""
        Kn = self.newton_matrix(x, p, load, project=project, forces=False)[1]
        try:
            d = (linear or LinearSolves(self)).solve(Kn, r)
        except RuntimeError:            # singular
            return None
        slope = float(r @ d)            # -phi'(0)
        if not (slope > 0 and np.all(np.isfinite(d))):
            return None
        xf = x.reshape(-1)
        if self.contacts:
            d = self._cap_contact_step(x, d)
            slope = float(r @ d)
        lin = quad = 0.0
        if self.num_cables:
            lin = float(d @ (load * (self.cable_force_columns(x) @ p)))
            quad = float(d @ (self.cable_matrix(p) @ d)) * load
        a = 1.0
        for _ in range(40):
            xn = xf.copy()
            xn[self.free_dofs] += a * d
            xn = xn.reshape(-1, 3)
            En, rnew = self.energy_and_residual(xn, p, load)
            rn_new = float(np.linalg.norm(rnew))
            merit = En - E + a * lin + 0.5 * a * a * quad
            accepted = merit <= -1e-4 * a * slope
            if not accepted and abs(merit) <= 1e-12 * (abs(E) + abs(En) + 1e-30):
                # At rounding level the energy cannot rank the steps: the residual does.
                accepted = rn_new < rn
            if accepted:
                return xn, rnew, rn_new, En
            a *= 0.5
        return None

    def solve(self, p, start: Solution | None, frame: int, time: float) -> Solution:
        """The equilibrium under pull ratios `p` from `start` (an equilibrium under other pull
        ratios: the last frame's, or a warm start) or from the rest shape: first Newton on the
        energy merit under the whole load at once; where that does not converge, load
        continuation on the residual merit.

        **Raises:** :class:`SimulationError` naming the frame and the residual when Newton
        does not converge even in the smallest load step allowed.
        """
        opts = self.options
        p = np.asarray(p, dtype=np.float64)
        ref = self.reference_force(p)
        # A floor at rounding level for a scene with no load at all (gravity off, p = 0).
        tol = max(opts.rtol * ref, 1e-12 * self.force_scale)
        loose = max(tol, opts.step_rtol * ref)
        if start is None:
            x0, p0 = self.X0, np.zeros_like(p)    # rest shape: zero load
            linear = LinearSolves(self)
        else:
            x0, p0 = start.x, np.asarray(start.p, dtype=np.float64)
            # The start's factorisation, if it has one, preconditions the first systems.
            linear = LinearSolves(self, start.cache.get("factor")
                                  or start.cache.get("newton_factor"))

        def load_at(s):  # (pull ratios, gravity factor) at continuation parameter s in [0, 1]
            if start is None:
                return p, s     # newton scales the pull ratios by the gravity factor
            return p0 + s * (p - p0), 1.0

        def solution(x, iterations, load_steps, rn):
            sol = Solution(x=x, p=p, iterations=iterations, load_steps=load_steps,
                           residual=rn / ref if ref else 0.0, linear=linear.stats())
            if linear.factor is not None:    # a neighbour's: preconditions a later warm start
                sol.cache["newton_factor"] = linear.factor
            return sol

        # 1. The whole load at once, from the start (the fast path: 28 iterations from rest on
        # the Reach trunk), or from the start's tangent prediction.
        x1 = x0 if start is None else self.tangent_prediction(x0, p0, p, linear)
        xn, ok, total_it, rn = self.newton(x1, *load_at(1.0), tol, linear=linear)
        if ok:
            return solution(xn, total_it, 1, rn)
        logger.debug("whole load failed after %d iterations (|r| %.3g): continuation",
                     total_it, rn)
        # 2. Load continuation: steps of the load parameter s from the start, each solved by
        # Newton on the residual merit from a secant prediction of the last two equilibria;
        # a step that fails is halved, one that converges quickly is doubled.
        x, s, ds = x0, 0.0, 1.0 / opts.load_steps
        x_prev = s_prev = None
        steps, last = 0, rn
        min_ds = 1.0 / (opts.load_steps * 2 ** opts.max_bisections)
        while s < 1.0:
            s_try = min(1.0, s + ds)
            final = s_try >= 1.0
            guess = x
            if x_prev is not None:
                guess = x + (s_try - s) / (s - s_prev) * (x - x_prev)
                if self.contacts:    # no prediction that carries nodes into an object
                    d = (guess - x).reshape(-1)[self.free_dofs]
                    d = self._cap_contact_step(x, d)
                    guess = x.reshape(-1).copy()
                    guess[self.free_dofs] += d
                    guess = guess.reshape(-1, 3)
                # The prediction only where it lowers the residual.
                pt, gt = load_at(s_try)
                if np.linalg.norm(self.residual(guess, pt, gt)) >= \
                        np.linalg.norm(self.residual(x, pt, gt)):
                    guess = x
            # The energy merit first: where it works it keeps to the branch that descends the
            # energy (|r|^2 has every equilibrium, stable or not, as a minimum); the residual
            # merit where it gives up.
            xn, ok, it, rn = self.newton(guess, *load_at(s_try), tol if final else loose,
                                         "energy", opts.step_iterations, linear)
            if not ok:
                xn, ok, it2, rn = self.newton(guess, *load_at(s_try), tol if final else loose,
                                              "residual", opts.step_iterations, linear)
                it += it2
            total_it += it
            last = rn
            logger.debug("load step %.4g -> %.4g: %s after %d (|r| %.3g)", s, s_try,
                         "converged" if ok else "failed", it, rn)
            if ok:
                x_prev, s_prev, x, s, steps = x, s, xn, s_try, steps + 1
                if it <= opts.step_iterations // 3:
                    ds *= 2.0
            else:
                ds *= 0.5
            # Without a budget, halving failed steps and doubling quick ones can creep on for
            # minutes (seen on the full Cylinder); an error lets the optimiser reject the p.
            over_budget = s < 1.0 and total_it >= opts.max_total_iterations
            if ds < min_ds or over_budget:
                why = (f"gave up after {total_it} Newton iterations in all (max_total_iterations"
                       f" = {opts.max_total_iterations}: raise it to let the continuation go "
                       f"on)" if over_budget else
                       f"stopped at the smallest load step after {total_it} iterations")
                raise SimulationError(
                    f"the static simulator found no equilibrium for frame {frame} (t = "
                    f"{time:.6g} s, p = {np.round(p, 6).tolist()}): Newton stopped at "
                    f"|residual| = {rn:.3g} N = {rn / ref:.3g} of the load (asked: "
                    f"{opts.rtol:g}) at load step {s:.4g} -> {s_try:.4g}: {why}, "
                    f"{steps} load steps converged. "
                    + self._limit_point_diagnosis(x0, x, s, x_prev, s_prev, s_try, load_at))
        return solution(x, total_it, steps, last)

    def _limit_point_diagnosis(self, x0, x, s, x_prev, s_prev, s_try, load_at) -> str:
        """The part of :meth:`solve`'s error that tells a limit point from a solver failure:
        the Jacobian's smallest singular value at the last two equilibria of the continuation
        and at the start. Near a limit point (fold) of the path it falls like
        ``sqrt(s* - s)``, so ``sigma^2`` is extrapolated linearly to the load ``s*`` where it
        vanishes (docs/physics.md "Static equilibrium", where it still fails). The smallest
        *eigenvalue* does not show it: ``K`` is not normal under the pinv map (on the test beam
        at p = (16, 4) the eigenvalue nearest 0 was 1.46 N/m where the smallest singular value
        was 1.24 and falling to 0 within 2e-4 of the load)."""
        sig0 = self.smallest_singular_value(x0, *load_at(0.0))
        sig = self.smallest_singular_value(x, *load_at(s))
        sig_prev = math.nan if x_prev is None else \
            self.smallest_singular_value(x_prev, *load_at(s_prev))
        head = (f"The Jacobian's smallest singular value is {sig:.3g} N/m at the last "
                f"equilibrium (load {s:.4g})"
                + ("" if x_prev is None else f", {sig_prev:.3g} at the one before (load "
                   f"{s_prev:.4g})") + f" and {sig0:.3g} at the start: ")
        fold = math.nan
        if x_prev is not None and sig < sig_prev:
            fold = s + sig ** 2 * (s - s_prev) / (sig_prev ** 2 - sig ** 2)
        if fold <= s + 4.0 * (s_try - s):
            return head + (
                f"falling as at a limit point, where the equilibrium path folds (sigma^2 "
                f"extrapolates to 0 at load {fold:.5g}): beyond it no equilibrium follows by "
                f"quasi-static loading and the pose snaps through. Lower or change the pull "
                f"ratios, or reach them from another pose (keyframes, a warm start)")
        return head + ("no sign of a limit point there (it does not fall towards 0), so this "
                       "is a failure of the solver: raise step_iterations or max_bisections, "
                       "or lower or change the pull ratios")

    def smallest_singular_value(self, x, p, load) -> float:
        """The smallest singular value of the exact Jacobian ``K`` at `x`: ``1 / |K^-1|_2``,
        by Lanczos (ARPACK) on ``K^-T K^-1`` with one factorisation (for :meth:`solve`'s
        error); 0 where ``K`` is singular, nan where ARPACK fails."""
        Kn = self.newton_matrix(x, p, load, project=False, forces=False)[1]
        v0 = np.random.default_rng(0).standard_normal(self.nfree)
        # No residual test on these solves: K^-T K^-1 squares K's condition (the full
        # Cylinder trunk at rest: sigma about 3e-5 N/m against diagonal entries up to 1.2e4),
        # so the composite misses Factor.solve's 1e-8 test (measured 7.6e-4) where each solve is
        # as accurate as LU gets; that test once made this report sigma = 0 for a regular K.
        try:
            fac = self.factorize(Kn)
        except RuntimeError:                  # an exactly singular factor
            try:
                fac = self.factorize(Kn, "superlu")
            except RuntimeError:
                return 0.0
        order, lu = fac.order, fac.lu

        def solve(v, trans):
            vn = np.empty_like(v)
            vn[order] = v
            return lu.solve(np.ascontiguousarray(vn), trans=trans)[order]

        op = spla.LinearOperator((self.nfree, self.nfree), dtype=np.float64,
                                 matvec=lambda v: solve(solve(v, "N"), "T"))
        try:
            lam = float(spla.eigsh(op, k=1, which="LA", v0=v0, tol=1e-6,
                                   return_eigenvectors=False)[0])
        except (spla.ArpackError, ValueError):
            return math.nan
        return 1.0 / math.sqrt(lam) if np.isfinite(lam) and lam > 0 else 0.0

    def tangent_prediction(self, x0, p0, p, linear: LinearSolves):
        """The equilibrium path's first-order prediction from the equilibrium `x0` under `p0`
        to pull ratios `p`: ``x0 + dx/dp (p - p0)``, ``K dx/dp = dr/dp = -A x0`` (the
        linearised solve, by `linear`); `x0` where that does not lower the residual (or `K`
        is singular). With contact, the step is capped like a Newton step."""
        dp = p - p0
        if not self.num_cables or not np.any(dp):
            return x0
        Kn = self.newton_matrix(x0, p0, 1.0, forces=False)[1]
        try:
            d = linear.solve(Kn, -(self.cable_force_columns(x0) @ dp))
        except RuntimeError:
            return x0
        if not np.all(np.isfinite(d)):
            return x0
        if self.contacts:
            d = self._cap_contact_step(x0, d)
        best, best_rn = x0, float(np.linalg.norm(self.residual(x0, p)))
        for a in (1.0, 0.5):     # the path curves: half the tangent step where that is better
            x1 = x0.reshape(-1).copy()
            x1[self.free_dofs] += a * d
            x1 = x1.reshape(-1, 3)
            rn = float(np.linalg.norm(self.residual(x1, p)))
            if rn < best_rn:
                best, best_rn = x1, rn
        return best

    def smallest_eigenvalue(self, x, p, load) -> complex | float:
        """The eigenvalue of the exact Jacobian ``K`` at `x` nearest 0 (shift-invert
        ARPACK), for the limit-point diagnosis of :meth:`solve`'s error; nan where ARPACK
        fails."""
        _, Kn, _ = self.newton_matrix(x, p, load, project=False)
        try:
            val = complex(spla.eigs(Kn, k=1, sigma=0.0, which="LM",
                                    return_eigenvectors=False)[0])
        except (RuntimeError, spla.ArpackError, ValueError):
            return math.nan
        return val.real if abs(val.imag) <= 1e-9 * abs(val) else val

    # --- adjoint -------------------------------------------------------------------------
    def adjoint(self, sol: Solution, G: np.ndarray) -> np.ndarray:
        """``dl/dp`` ``(R, C)`` of the equilibrium `sol` for R cotangents `G` ``(R, N, 3)``:
        ``K^T lambda = g``, ``dl/dp_c = -lambda . A_c x`` with the exact (unprojected)
        Jacobian ``K = -dr/dx`` at the equilibrium (factorised once per solution, kept in its
        cache)."""
        g = np.ascontiguousarray(G.reshape(len(G), -1)[:, self.free_dofs].T)  # (nfree, R)
        # The factorisation at this equilibrium where a VJP made one already (a Newton
        # iteration's, a step back, preconditions GMRES too poorly for the 1e-10 asked here:
        # measured, it costs more than it saves). The 1e-10 residual (the factor's own check
        # is 1e-8) keeps the gradient within rounding of a direct solve's.
        linear = LinearSolves(self, sol.cache.get("factor"), rtol=1e-10)
        Kn = sol.cache.get("exact_matrix")
        if Kn is None:
            Kn = self.newton_matrix(sol.x, sol.p, 1.0, project=False, forces=False)[1]
            sol.cache["exact_matrix"] = Kn
        lam_ = linear.solve(Kn, g, trans="T")
        if linear.factorisations:
            sol.cache["factor"] = linear.factor
        if lam_.ndim == 1:
            lam_ = lam_[:, None]
        cols = self.cable_force_columns(sol.x)                               # (nfree, C)
        return -(lam_.T @ cols)
