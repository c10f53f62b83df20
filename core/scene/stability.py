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
the assembled sparse matrices. Cables and contact add stiffness that this leaves out: their
own limits are in docs/physics.md.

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
                  mu: float, lam: float, damping: float) -> dict[str, float]:
    """The eigenvalue estimate of the largest stable explicit time step.

    **Arguments:**

    - `nodes`, `tets`: the rest mesh.
    - `masses`: ``(N,)`` lumped node masses.
    - `fixed`: ``(N,)`` boolean mask of the nodes that do not move (and of massless nodes).
    - `mu`, `lam`: the Neo-Hookean model's Lame parameters; `damping`: its k_d (Pa s).

    **Returns:** ``{"dt": ..., "lambda_K": ..., "lambda_C": ...}``.
    """
    free = ~fixed & (masses > 0)
    K = linear_stiffness(nodes, tets, 0.75 * mu, lam - 0.625 * mu)
    lambda_K = largest_eigenvalue(K, np.repeat(masses, 3), np.repeat(free, 3))
    lambda_C = 0.0
    if damping > 0:
        lambda_C = damping * largest_eigenvalue(laplacian(nodes, tets), masses, free)
    return {"dt": explicit_dt_limit(lambda_K, lambda_C), "lambda_K": lambda_K,
            "lambda_C": lambda_C}
