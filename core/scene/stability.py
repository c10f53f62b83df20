"""The largest stable explicit time step of a scene, from the stiffness over the lumped mass.

Semi-implicit Euler (docs/physics.md) on the linearised system ``M a + C v + K u = 0`` is stable
for a mode of angular frequency w and damping rate c (per unit mass) while
``dt^2 w^2 + 2 dt c < 4``. With ``lambda_K``, the largest eigenvalue of ``M^-1 K`` (the largest
w^2), and ``lambda_C``, the largest of ``M^-1 C``, the bound

    dt_stable = (sqrt(lambda_C^2 + 4 lambda_K) - lambda_C) / lambda_K

holds for every mode; without damping it is ``2 / sqrt(lambda_K)``. ``K`` is the stiffness of the
rest-stable Neo-Hookean model linearised at rest (linear elasticity with the Lame parameters
``3 mu / 4`` and ``lambda - 5 mu / 8``: at F = I + H its stress is
``(3 mu / 2) eps + (lambda - 5 mu / 8) tr(eps) I``), ``C = k_d L`` where L is the vector
Laplacian of the damping stress ``k_d dF``, and ``M`` the lumped masses of the free nodes (fixed
nodes do not move). The eigenvalues come from a few Lanczos iterations (scipy's ``eigsh``) on
the assembled sparse matrices.

Under load (:func:`load_terms`, used by :meth:`cablegrad.Scene.stable_dt_estimates`): each
contact object's penalty stiffness on every surface node joins K before the eigenvalue is taken
(the worst case: all of them in contact at once), and the cables' interval springs at their
pull-ratio bound and their via-point damping add the spectral norms of their mass-scaled
matrices (a bound on how far they move the eigenvalues, Bauer-Fike). The stiffening of a shape
deformed by the cables is not in the estimate: a time step above :data:`LOAD_WARNING` times it
is warned about.

The quick fallback, :meth:`cablegrad.scene.mesh.TetMesh.min_height` over the dilatational wave
speed, is what a mesh too large to assemble gets; on the shipped meshes it is 1.01 to 1.9 times
smaller (1.7 on the paper's trunks), but it is no guarantee: on a coarse beam of one element
across it lies above the eigenvalue estimate, which the rollout confirms (stable at 0.98 times
the estimate, diverging at 1.02 times).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

#: Meshes with more tetrahedra than this get the element-height bound instead of Lanczos
#: (assembling K takes 144 entries of 8 bytes per element, about 1.2 GB at this size).
MAX_TETS_FOR_EIGENVALUES = 1_000_000
#: ``scene check`` and ``run`` warn about a time step above this fraction of the estimate: the
#: estimate is linear at rest, and a robot deformed by its cables is stiffer (the shipped
#: Reach trunk with its cables at p = 1 runs at 0.75 times the elastic estimate and diverges at
#: 0.8 times it: tests/test_mesh_and_cables.py, marked slow).
LOAD_WARNING = 0.75


def shape_gradients(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the four linear shape functions of every element and the rest volumes.

    **Returns:** ``(G (M, 4, 3), volumes (M,))``; ``G[e, a]`` is grad N_a in element e.
    """
    x = nodes[tets]
    Dm = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))   # columns X1-X0, X2-X0, X3-X0
    Dm_inv = np.linalg.inv(Dm)                           # rows: grad N_1..N_3
    G = np.concatenate([-Dm_inv.sum(1, keepdims=True), Dm_inv], axis=1)
    return G, np.abs(np.linalg.det(Dm)) / 6.0


def linear_stiffness(nodes: np.ndarray, tets: np.ndarray, mu: float, lam: float) -> sp.csr_matrix:
    """The linear-elasticity stiffness ``K (3N, 3N)`` with Lame parameters `mu`, `lam`.

    ``K_ab,ij = V (lam G_ai G_bj + mu G_aj G_bi + mu delta_ij G_a . G_b)`` per element.
    """
    G, V = shape_gradients(nodes, tets)
    eye = np.eye(3)
    dot = np.einsum("eak,ebk->eab", G, G)
    blocks = (lam * np.einsum("eai,ebj->eabij", G, G) + mu * np.einsum("eaj,ebi->eabij", G, G)
              + mu * dot[:, :, :, None, None] * eye) * V[:, None, None, None, None]
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(len(tets), 12)   # (M, 12): a-major
    vals = np.transpose(blocks, (0, 1, 3, 2, 4)).reshape(len(tets), 12, 12)
    rows = np.repeat(dof, 12, axis=1).ravel()
    cols = np.tile(dof, (1, 12)).ravel()
    n = 3 * len(nodes)
    return sp.csr_matrix((vals.ravel(), (rows, cols)), shape=(n, n))


def laplacian(nodes: np.ndarray, tets: np.ndarray) -> sp.csr_matrix:
    """The scalar Laplacian ``L (N, N)``: ``sum_e V_e G_a . G_b`` (one block of the damping)."""
    G, V = shape_gradients(nodes, tets)
    vals = np.einsum("eak,ebk->eab", G, G) * V[:, None, None]
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    return sp.csr_matrix((vals.ravel(), (rows, cols)), shape=(len(nodes), len(nodes)))


def largest_eigenvalue(A: sp.spmatrix, mass: np.ndarray, free: np.ndarray) -> float:
    """The largest eigenvalue of ``M^-1 A`` over the free rows and columns.

    Computed as that of the symmetric ``M^-1/2 A M^-1/2`` by Lanczos (``eigsh``); its Ritz value
    approaches the eigenvalue from below, so it is raised by the residual tolerance.
    """
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigsh

    idx = np.flatnonzero(free)
    if idx.size == 0:
        return 0.0
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        scale = 1.0 / np.sqrt(mass[idx])
        S = sp.diags(scale) @ A.tocsr()[idx][:, idx] @ sp.diags(scale)
    if not np.all(np.isfinite(S.data)):
        return float("inf")  # an absurd material (a density of 1e-300): no step is stable
    if idx.size <= 3:
        return float(np.linalg.eigvalsh(S.toarray()).max())
    tol = 1e-6
    try:
        value = eigsh(S, k=1, which="LA", tol=tol, ncv=min(idx.size, 24),
                      maxiter=5000, return_eigenvectors=False)[0]
    except ArpackNoConvergence as exc:
        if len(exc.eigenvalues) == 0:
            # Gershgorin: every eigenvalue lies below the largest absolute row sum.
            return float(np.abs(S).sum(axis=1).max())
        value = exc.eigenvalues.max()
    except ArpackError:
        return float(np.abs(S).sum(axis=1).max())  # Gershgorin, as above
    return float(value) * (1 + 10 * tol)


def explicit_dt_limit(lambda_K: float, lambda_C: float = 0.0) -> float:
    """The largest dt with ``dt^2 lambda_K + 2 dt lambda_C <= 4`` (inf without stiffness)."""
    if not (np.isfinite(lambda_K) and np.isfinite(lambda_C)):
        return 0.0  # unbounded stiffness or damping over the mass: no step is stable
    if lambda_K <= 0:
        return float("inf") if lambda_C <= 0 else 2.0 / lambda_C
    # The root 4 / (sqrt(lc^2 + 4 lk) + lc) (the same as (sqrt(lc^2 + 4 lk) - lc) / lk, without
    # its cancellation when lk << lc^2), in numpy floats: lc^2 of an absurd damping overflows
    # to inf, not an error.
    lk, lc = np.float64(lambda_K), np.float64(lambda_C)
    with np.errstate(over="ignore"):
        if not np.isfinite(lc * lc + 4 * lk):
            return float(1.0 / lc) if lc * lc >= 4 * lk else float(2.0 / np.sqrt(lk))
        return float(4.0 / (np.sqrt(lc * lc + 4 * lk) + lc))


def eigenvalue_dt(nodes: np.ndarray, tets: np.ndarray, masses: np.ndarray, fixed: np.ndarray,
                  mu: float, lam: float, damping: float, *, contact_nodes=None,
                  contact_stiffness: float = 0.0, contact_damping: float = 0.0
                  ) -> dict[str, float]:
    """The eigenvalue estimate of the largest stable explicit time step.

    **Arguments:**

    - `nodes`, `tets`: the rest mesh.
    - `masses`: ``(N,)`` lumped node masses.
    - `fixed`: ``(N,)`` boolean mask of the nodes that do not move (and of massless nodes).
    - `mu`, `lam`: the Neo-Hookean model's Lame parameters; `damping`: its k_d (Pa s).
    - `contact_nodes`, `contact_stiffness`: the nodes that can touch a contact object (the
      surface) and the largest contact stiffness (N/m): K gets ``contact_stiffness`` on each of
      them, the worst case of every one in contact at once (adding stiffness only raises the
      eigenvalues, so no subset in contact is worse); `contact_damping` (N s/m) likewise joins
      the damping of those nodes.

    **Returns:** ``{"dt": ..., "lambda_K": ..., "lambda_C": ...}``.
    """
    free = ~fixed & (masses > 0)
    K = linear_stiffness(nodes, tets, 0.75 * mu, lam - 0.625 * mu)
    if contact_stiffness > 0 and contact_nodes is not None and len(contact_nodes):
        touch = np.zeros(len(nodes))
        touch[np.asarray(contact_nodes)] = contact_stiffness
        K = K + sp.diags(np.repeat(touch, 3))
    lambda_K = largest_eigenvalue(K, np.repeat(masses, 3), np.repeat(free, 3))
    lambda_C = 0.0
    touching = contact_nodes is not None and len(contact_nodes) and contact_damping > 0
    if damping > 0 or touching:
        C = damping * laplacian(nodes, tets)
        if touching:
            extra = np.zeros(len(nodes))
            extra[np.asarray(contact_nodes)] = contact_damping
            C = C + sp.diags(extra)
        lambda_C = largest_eigenvalue(C, masses, free)
    return {"dt": explicit_dt_limit(lambda_K, lambda_C), "lambda_K": lambda_K,
            "lambda_C": lambda_C}


def _norm2_bound(E: sp.spmatrix) -> float:
    """An upper bound of the spectral norm of `E`: its largest singular value by Lanczos
    (raised by the tolerance), else sqrt(||E||_1 ||E||_inf), which always holds."""
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, svds

    E = sp.csr_matrix(E)
    if E.nnz == 0:
        return 0.0
    holder = float(np.sqrt(np.abs(E).sum(axis=0).max() * np.abs(E).sum(axis=1).max()))
    if min(E.shape) <= 3:
        return float(np.linalg.norm(E.toarray(), 2))
    try:
        value = svds(E, k=1, tol=1e-6, maxiter=5000, return_singular_vectors=False)[0]
    except (ArpackError, ArpackNoConvergence, ValueError):
        return holder
    return min(holder, float(value) * (1 + 1e-5))


def load_terms(cable_model, masses: np.ndarray, fixed: np.ndarray, pull_bound: np.ndarray,
               contact_stiffness: float = 0.0, contact_damping: float = 0.0
               ) -> dict[str, float]:
    """What the cables and contact add to the largest eigenvalues of ``M^-1 K`` and
    ``M^-1 C``, as bounds.

    A cable interval (a, b) is a spring of stiffness ``p k`` between the via points
    ``h = W x``; the via forces reach the nodes through the force map ``F`` (``W^+`` or
    ``W^T``), so the cables' node stiffness is ``K_c = F D^T diag(p k) D W`` per coordinate
    (D takes the differences of the intervals' via points) and their damping
    ``C_c = F diag(b) W``. Contact pushes every node in contact with its object's penalty
    stiffness and damping. ``K_c`` is not symmetric with the pinv map, so its term is the
    spectral norm of ``M^-1/2 K_c M^-1/2``, which bounds how far it moves the eigenvalues of the
    symmetric elastic part (Bauer-Fike); contact adds at most ``k / m`` of the lightest free
    node.

    **Arguments:**

    - `cable_model`: the scene's :class:`cablegrad.scene.cables.CableModel`.
    - `masses`, `fixed`: ``(N,)`` lumped masses and the mask of the nodes that do not move.
    - `pull_bound`: ``(C,)`` the largest pull ratio of each cable.
    - `contact_stiffness`, `contact_damping`: the largest of the contact objects (0: none),
      bounded here by their value over the lightest free node (:func:`eigenvalue_dt` takes
      the stiffness into its eigenvalue instead, which is tighter).

    **Returns:** ``{"cables_K", "cables_C", "contact_K", "contact_C"}`` (1/s^2 and 1/s).
    """
    free = ~fixed & (masses > 0)
    idx = np.flatnonzero(free)
    out = {"cables_K": 0.0, "cables_C": 0.0, "contact_K": 0.0, "contact_C": 0.0}
    if idx.size == 0:
        return out
    m = cable_model
    scale = sp.diags(1.0 / np.sqrt(masses[idx]))
    W = m.W()[:, idx]
    F = m.force_map().tocsr()[idx]
    if len(m.interval_a):
        rows = np.repeat(np.arange(len(m.interval_a)), 2)
        cols = np.stack([m.interval_b, m.interval_a], 1).ravel()
        vals = np.tile([1.0, -1.0], len(m.interval_a))
        D = sp.csr_matrix((vals, (rows, cols)), shape=(len(m.interval_a), m.num_vias))
        k = np.asarray(pull_bound, np.float64)[m.interval_cable] * m.stiffness[m.interval_cable]
        Kc = F @ (D.T @ sp.diags(k) @ D) @ W
        out["cables_K"] = _norm2_bound(scale @ Kc @ scale)
    b = m.damping[m.via_cable]
    if np.any(b > 0):
        out["cables_C"] = _norm2_bound(scale @ (F @ sp.diags(b) @ W) @ scale)
    lightest = float(masses[idx].min())
    out["contact_K"] = float(contact_stiffness) / lightest
    out["contact_C"] = float(contact_damping) / lightest
    return out
