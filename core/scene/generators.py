"""Robot generators usable from scene files (``[robot] generator = "NAME"``).

A generator is a callable taking keyword parameters and returning a :class:`GeneratedRobot`.
Generators register through the ``cablegrad_generators`` hook like every other plugin.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cablegrad.errors import SceneError
from cablegrad.scene.cables import Cable
from cablegrad.scene.mesh import TetMesh, signed_volumes
from cablegrad.scene.model import FixedRegion

# Six tetrahedra of a cube (Kuhn / Freudenthal split along the 0-7 diagonal): conforming across
# neighbouring cubes, so a grid of cubes gives a valid mesh.
_CUBE_TETS = np.array([[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7],
                       [0, 5, 1, 7]])


@dataclass
class GeneratedRobot:
    """What a generator returns, in its own frame (the scene's [robot] transform is applied after).

    **Fields:**

    - `mesh`: the :class:`TetMesh`.
    - `cables`: default cables (used when the scene file lists none).
    - `fixed`: default fixed region (used when the scene file has no [fixed] table).
    - `info`: parameters and quality numbers worth reporting.
    - `parts`: named groups of node indices (e.g. the starfish's ``finger0..``), kept by the
      scene as ``Scene.parts`` for per-part task metrics.
    """

    mesh: TetMesh
    cables: list[Cable] = field(default_factory=list)
    fixed: FixedRegion | None = None
    info: dict = field(default_factory=dict)
    parts: dict = field(default_factory=dict)


def box_tet_mesh(lo, hi, cells) -> TetMesh:
    """A structured tetrahedral mesh of the box [lo, hi] with ``cells`` = (nx, ny, nz) cubes,
    each split into six tetrahedra."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = np.asarray(cells, dtype=int)
    if n.shape != (3,) or np.any(n < 1):
        raise SceneError(f"box mesh cells must be three integers >= 1, got {cells!r}")
    axes = [np.linspace(lo[i], hi[i], n[i] + 1) for i in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def nid(i, j, k):
        return (i * (n[1] + 1) + j) * (n[2] + 1) + k

    i, j, k = (a.ravel() for a in np.meshgrid(*[np.arange(m) for m in n], indexing="ij"))
    corners = np.stack([nid(i + (c >> 2 & 1), j + (c >> 1 & 1), k + (c & 1)) for c in range(8)], 1)
    tets = corners[:, _CUBE_TETS].reshape(-1, 4)
    # Orient here so a generated mesh carries no "re-ordered" note.
    flip = signed_volumes(nodes, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return TetMesh.from_arrays(nodes, tets, source="generator:box")


def beam(size=(0.02, 0.1, 0.02), cells=(4, 20, 4), cable_offset=0.006, cable_vias=6,
         fixed_length=0.005, cable_stiffness=100.0, cable_damping=0.01) -> GeneratedRobot:
    """A rectangular beam hanging down along -y from y = 0, with one cable on its +x side.

    **Arguments:**

    - `size`: (width x, length y, depth z) in metres.
    - `cells`: cubes along x, y, z (six tetrahedra each).
    - `cable_offset`: the cable's x position (m), inside the beam (|offset| < width / 2).
    - `cable_vias`: via points, evenly spaced from just below the fixed region to the tip.
    - `fixed_length`: nodes with y >= -fixed_length are fixed.
    - `cable_stiffness`, `cable_damping`: the cable's k (N/m) and b (kg/s).

    **Returns:** a :class:`GeneratedRobot` with one cable ``"cable0"``.
    """
    sx, sy, sz = (float(v) for v in size)
    mesh = box_tet_mesh([-sx / 2, -sy, -sz / 2], [sx / 2, 0.0, sz / 2], cells)
    if not abs(cable_offset) < sx / 2:
        raise SceneError(f"beam cable_offset {cable_offset} must lie inside the beam "
                         f"(|offset| < {sx / 2})")
    ys = np.linspace(-fixed_length - 0.05 * sy, -0.97 * sy, int(cable_vias))
    # Nudge via points off element faces so each has a unique containing tetrahedron.
    vias = np.stack([np.full_like(ys, cable_offset), ys, np.full_like(ys, 1e-4 * sz)], 1)
    cable = Cable("cable0", vias, cable_stiffness, cable_damping)
    fixed = FixedRegion(box_min=np.array([-sx, -fixed_length, -sz]),
                        box_max=np.array([sx, 1.0, sz]))
    return GeneratedRobot(mesh, [cable], fixed, {"size": [sx, sy, sz], "cells": list(cells)})


# --------------------------------------------------------------------------------------------
# Layered prism meshes: a planar triangulation extruded through z layers, every prism split into
# three tetrahedra. The split of each prism follows its triangle's vertex numbering (the
# diagonal of every side quad runs from the lower-numbered vertex's bottom node to the
# higher-numbered vertex's top node), so neighbouring prisms always agree on the shared quad and
# the mesh is conforming whatever the triangulation (Dompierre et al. 1999).


def _loft(inner: np.ndarray, inner_angle: np.ndarray, outer: np.ndarray,
          outer_angle: np.ndarray) -> list:
    """Triangles joining two closed rings of vertex ids, merged by increasing angle."""
    tris = []
    ni, no = len(inner), len(outer)
    i = j = 0
    # Walk once round both rings; each step adds a triangle on the ring whose next vertex comes
    # first by angle (angles are unwrapped so the walk never jumps at 2 pi).
    ai = np.append(inner_angle, inner_angle[0] + 2 * np.pi)
    ao = np.append(outer_angle, outer_angle[0] + 2 * np.pi)
    while i < ni or j < no:
        if j < no and (i >= ni or ao[j + 1] <= ai[i + 1]):
            tris.append([inner[i % ni], outer[j % no], outer[(j + 1) % no]])
            j += 1
        else:
            tris.append([inner[i % ni], outer[j % no], inner[(i + 1) % ni]])
            i += 1
    return tris


def _polar_disk(ring_counts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit disk triangulated by a centre vertex and concentric rings.

    **Returns:** ``(points (P, 2), triangles (T, 3), ring (P,))``; ring k has
    ``ring_counts[k - 1]`` vertices at angles ``2 pi m / n`` (m = 0..n-1) on radius
    ``k / len(ring_counts)``; ``ring`` is each vertex's ring (0 for the centre).
    """
    pts, ring, tris = [[0.0, 0.0]], [0], []
    prev_ids, prev_ang = None, None
    nr = len(ring_counts)
    for k, n in enumerate(ring_counts, start=1):
        ang = 2 * np.pi * np.arange(n) / n
        ids = np.arange(len(pts), len(pts) + n)
        pts.extend(np.stack([np.cos(ang), np.sin(ang)], 1) * (k / nr))
        ring.extend([k] * n)
        if prev_ids is None:
            tris.extend([[0, ids[m], ids[(m + 1) % n]] for m in range(n)])
        else:
            tris.extend(_loft(prev_ids, prev_ang, ids, ang))
        prev_ids, prev_ang = ids, ang
    return np.asarray(pts), np.asarray(tris, dtype=np.int64), np.asarray(ring)


def _extrude(layer_points, z_layers, triangles, active=None, rank=None):
    """Prisms over a planar triangulation between consecutive z layers, split into tetrahedra.

    **Arguments:**

    - `layer_points`: ``(L, P, 2)`` the planar vertices' x, y at each of the L layers.
    - `z_layers`: ``(L,)`` increasing heights.
    - `triangles`: ``(T, 3)`` planar triangles.
    - `active`: ``(T, L - 1)`` which prisms exist (default: all).
    - `rank`: ``(L - 1, P)`` an ordering of the planar vertices per layer interval (default:
      their index). Each side quad of a prism gets the diagonal from the bottom node of its
      lower-ranked vertex to the top node of the other; a prism's three diagonals then never
      form a cycle, and neighbours in one interval share their quads' diagonals, so any ranking
      gives a conforming mesh. It picks the short diagonals where the cross-section grows or
      shrinks.

    **Returns:** ``(nodes (N, 3), tets (M, 4), node_vertex (N,), node_layer (N,))``, positively
    oriented, with unused nodes dropped.
    """
    L, P = len(z_layers), layer_points.shape[1]
    T = len(triangles)
    active = np.ones((T, L - 1), bool) if active is None else np.asarray(active, bool)
    rank = np.tile(np.arange(P), (L - 1, 1)) if rank is None else np.asarray(rank)
    t_idx, l_idx = np.nonzero(active)
    tri = triangles[t_idx]
    order = np.argsort(rank[l_idx[:, None], tri], axis=1, kind="stable")
    tri = np.take_along_axis(tri, order, axis=1)
    lo, hi = l_idx * P, (l_idx + 1) * P
    A, B, C = tri[:, 0], tri[:, 1], tri[:, 2]
    tets = np.stack([
        np.stack([A + lo, B + lo, C + lo, C + hi], 1),
        np.stack([A + lo, B + lo, B + hi, C + hi], 1),
        np.stack([A + lo, A + hi, B + hi, C + hi], 1)], 1).reshape(-1, 4)
    used = np.zeros(L * P, bool)
    used[tets.ravel()] = True
    new_id = np.cumsum(used) - 1
    layer = np.repeat(np.arange(L), P)
    vertex = np.tile(np.arange(P), L)
    xy = layer_points.reshape(L * P, 2)
    nodes = np.column_stack([xy, np.asarray(z_layers, float)[layer]])[used]
    tets = new_id[tets]
    flip = signed_volumes(nodes, tets) < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return nodes, tets, vertex[used], layer[used]


def _subdivide(knots, spacing: float) -> np.ndarray:
    """Heights through every knot, each interval cut into equal parts no longer than `spacing`."""
    out = [knots[0]]
    for z0, z1 in zip(knots[:-1], knots[1:], strict=True):
        n = max(1, int(np.ceil((z1 - z0) / spacing - 1e-9)))
        out.extend(z0 + (z1 - z0) * np.arange(1, n + 1) / n)
    return np.asarray(out)


def _design_to_world(points: np.ndarray) -> np.ndarray:
    """Millimetres along +z to the world frame: scale by 0.001, then +90 degrees about x."""
    p = np.asarray(points, float) * 1e-3
    return np.column_stack([p[:, 0], -p[:, 2], p[:, 1]])


def _quality(mesh: TetMesh) -> dict:
    from cablegrad.scene.model import Material

    height = mesh.min_height()
    return {"vertices": mesh.num_nodes, "tetrahedra": mesh.num_tets,
            "min_dihedral_deg": round(mesh.min_dihedral_angle(), 3),
            "min_height": height,
            # Scene.stable_dt for the paper's material (E 149 kPa, nu 0.4, rho 1080).
            "stable_dt_paper_material": height / Material().wave_speed()}


_TRUNK_VARIANTS = {
    # Short trunk (Reach, Avoidance): 9 blocks, 300 mm, 3 cables ending at different heights.
    "short": dict(diameters=[35, 32.5, 30, 27.5, 25, 25, 25, 25, 25],
                  heights=[20, 20, 20, 20, 20, 20, 15, 15, 15],
                  cables_per_block=[3, 3, 3, 3, 3, 2, 2, 1, 1],
                  ring_vertices=[9, 18], axial_spacing=4.0, cone_layers=3),
    # Long trunk (Cylinder): 15 blocks, 480 mm, 5 cables through every block.
    "long": dict(diameters=[35, 32.5, 30, 27.5, 25, 25, 25, 25, 25, 20, 20, 20, 20, 20, 20],
                 heights=[20] * 6 + [15] * 9, cables_per_block=[5] * 15,
                 ring_vertices=[5, 15], axial_spacing=4.0, cone_layers=2),
}


def _ring_counts(default, resolution: float, multiple: int) -> list[int]:
    """Ring vertex counts at a resolution: ``ceil(len(default) resolution)`` rings, counts
    interpolated over the radius fraction (0 at the centre) times the resolution, each a
    multiple of `multiple` so the outer ring passes through every cable's angle."""
    n = max(1, int(np.ceil(len(default) * resolution - 1e-9)))
    frac = np.arange(1, len(default) + 1) / len(default)
    want = np.interp(np.arange(1, n + 1) / n, np.r_[0.0, frac], np.r_[0.0, default]) * resolution
    return [int(multiple * max(1, round(w / multiple))) for w in want]


def trunk(variant: str = "short", *, diameters=None, heights=None, cables_per_block=None,
          resolution: float = 1.0, ring_vertices=None, axial_spacing: float | None = None,
          cone_layers: int | None = None, neck_diameter: float = 10.0, cone_height: float = 7.5,
          cable_inset: float = 2.5, via_inset: float = 0.5, fixed_height: float = 10.0,
          frame: str = "world", cable_stiffness: float = 100.0,
          cable_damping: float = 0.01) -> GeneratedRobot:
    """The paper's trunk ("caterpillar"): a stack of blocks bent by cables (docs/experiments.md).

    Block i is a cylinder of diameter ``D_i`` and height ``H_i`` with a cone of height
    `cone_height` below and above it tapering to a neck of `neck_diameter`; block i starts at
    ``z_i = sum_{j<i} (H_j + 2 cone_height)``. Cable j of n (n = cables in the first block) runs at
    angle ``2 j 360 / n`` degrees and radius ``r_i = D_i / 2 - cable_inset``, with two via points
    per block it passes where it meets the cones (`via_inset` inside), ordered base to tip.

    The mesh is a body of revolution: a polar disk (a centre vertex and concentric rings, the
    outer ring through every cable's angle) scaled to the profile radius at each z layer (layers
    at every cone/cylinder kink; `cone_layers` per cone, cylinders cut to at most
    `axial_spacing`), extruded into prisms of three tetrahedra. In a cone the prisms' side
    diagonals run the short way (from the outer bottom node where the trunk widens upward, from
    the inner one where it narrows), which keeps the cone elements well shaped.

    **Arguments:**

    - `variant`: ``"short"`` (Reach, Avoidance: 9 blocks, 3 cables) or ``"long"`` (Cylinder: 15
      blocks, 5 cables); supplies every default below that is None.
    - `diameters`, `heights`, `cables_per_block`: per-block D_i, H_i (mm) and how many cables
      pass block i (non-increasing; cable j passes the blocks whose count exceeds j).
    - `resolution`: mesh density factor (> 0): rings and ring vertices scale with it, layers per
      cone become ``ceil(cone_layers x resolution)``, the cylinder spacing
      ``axial_spacing / resolution``; vertex and element counts grow monotonically with it.
    - `ring_vertices`: vertices of each ring of the cross-section at resolution 1, inner to
      outer (each rounded to a multiple of the cable count, so every cable runs under ring
      vertices).
    - `axial_spacing`: the largest layer spacing in the cylinders (mm) at resolution 1.
    - `cone_layers`: layers per cone at resolution 1.
    - `neck_diameter`, `cone_height`, `cable_inset`, `via_inset`: the geometry above (mm).
    - `fixed_height`: nodes with design z <= this (mm) are fixed (world y >= -fixed_height/1000).
    - `frame`: ``"world"`` (default): metres, hanging along -y from y = 0, so the scene file needs
      no transform; ``"design"``: millimetres along +z from z = 0 (the scene then needs
      ``scale = 0.001`` and ``rotation = [90, 0, 0]`` to hang the same way).
    - `cable_stiffness`, `cable_damping`: every cable's k (N/m) and b (kg/s).

    **Returns:** a :class:`GeneratedRobot` with cables ``cable0..``; ``info`` holds the counts,
    the smallest dihedral angle, the smallest element height (m) and the stable time step for
    the paper's material (``Scene.stable_dt``'s estimate).
    """
    if variant not in _TRUNK_VARIANTS:
        raise SceneError(f"trunk variant {variant!r} is not one of "
                         f"{', '.join(_TRUNK_VARIANTS)}")
    base = _TRUNK_VARIANTS[variant]
    D = np.asarray(base["diameters"] if diameters is None else diameters, float)
    H = np.asarray(base["heights"] if heights is None else heights, float)
    counts = np.asarray(base["cables_per_block"] if cables_per_block is None
                        else cables_per_block)
    ring_vertices = base["ring_vertices"] if ring_vertices is None else ring_vertices
    axial_spacing = base["axial_spacing"] if axial_spacing is None else axial_spacing
    cone_layers = base["cone_layers"] if cone_layers is None else cone_layers
    nb = len(D)
    if D.ndim != 1 or nb == 0 or H.shape != (nb,) or counts.shape != (nb,):
        raise SceneError(f"trunk diameters, heights and cables_per_block must be lists of the same "
                         f"non-zero length, got {D.size}, {H.size}, {counts.size}")
    if not np.issubdtype(counts.dtype, np.integer):
        raise SceneError(f"trunk cables_per_block must be integers, got {counts.tolist()}")
    if np.any(H <= 0) or not cone_height > 0 or not neck_diameter > 0:
        raise SceneError("trunk heights, cone_height and neck_diameter must all be > 0 mm")
    if np.any(D - 2 * cable_inset <= neck_diameter):
        i = int(np.argmax(D - 2 * cable_inset <= neck_diameter))
        raise SceneError(f"trunk block {i}: diameter {D[i]} mm leaves its cable (radius "
                         f"{D[i] / 2 - cable_inset} mm) inside the {neck_diameter} mm neck; "
                         f"diameters must exceed neck_diameter + 2 cable_inset")
    if counts[0] < 1 or np.any(counts < 0) or np.any(np.diff(counts) > 0):
        raise SceneError(f"trunk cables_per_block must start >= 1 and never increase, got "
                         f"{counts.tolist()}")
    if not (resolution > 0 and axial_spacing > 0 and int(cone_layers) >= 1):
        raise SceneError(f"trunk resolution and axial_spacing must be > 0 and cone_layers >= 1, "
                         f"got {resolution}, {axial_spacing}, {cone_layers}")
    if len(ring_vertices) == 0 or min(ring_vertices) < 3:
        raise SceneError(f"trunk ring_vertices must list at least one ring of >= 3 vertices, got "
                         f"{ring_vertices!r}")
    if frame not in ("world", "design"):
        raise SceneError(f"trunk frame must be 'world' or 'design', got {frame!r}")
    ncab = int(counts[0])
    rings = _ring_counts(ring_vertices, resolution, ncab)
    spacing = axial_spacing / resolution
    ncone = max(1, int(np.ceil(int(cone_layers) * resolution - 1e-9)))

    # Profile radius R(z): piecewise linear through the kinks of every block.
    hc, rn = float(cone_height), neck_diameter / 2
    z0 = np.concatenate([[0.0], np.cumsum(H + 2 * hc)])[:-1]
    kz = np.concatenate([[0.0], np.column_stack([z0 + hc, z0 + hc + H, z0 + 2 * hc + H]).ravel()])
    kr = np.concatenate([[rn], np.column_stack([D / 2, D / 2, np.full(nb, rn)]).ravel()])
    parts = [kz[:1]]
    for k in range(len(kz) - 1):
        n = ncone if k % 3 != 1 else max(1, int(np.ceil((kz[k + 1] - kz[k]) / spacing - 1e-9)))
        parts.append(kz[k] + (kz[k + 1] - kz[k]) * np.arange(1, n + 1) / n)
    z_layers = np.concatenate(parts)
    radius = np.interp(z_layers, kz, kr)

    disk, tris, ring = _polar_disk(rings)
    # Rank outer rings first where the trunk widens upward, inner rings first where it narrows.
    P = len(disk)
    grows = (np.diff(radius) > 0)[:, None]
    rank = np.where(grows, ring.max() - ring, ring) * P + np.arange(P)
    nodes, tets, _, _ = _extrude(disk[None] * radius[:, None, None], z_layers, tris, rank=rank)

    cables = []
    r_cab = D / 2 - cable_inset
    c = hc * (D - 2 * r_cab) / (D - neck_diameter)
    for j in range(ncab):
        theta = np.radians(2 * j * 360.0 / ncab)
        blocks = np.flatnonzero(counts > j)
        z = np.column_stack([z0 + hc - c + via_inset, z0 + hc + H + c - via_inset])[blocks].ravel()
        r = np.repeat(r_cab[blocks], 2)
        pts = np.column_stack([r * np.cos(theta), r * np.sin(theta), z])
        cables.append(Cable(f"cable{j}", pts, cable_stiffness, cable_damping))

    if frame == "world":
        nodes = _design_to_world(nodes)
        cables = [Cable(cb.name, _design_to_world(cb.via_points), cb.stiffness, cb.damping)
                  for cb in cables]
        fixed = FixedRegion(box_min=np.array([-1.0, -fixed_height * 1e-3, -1.0]),
                            box_max=np.array([1.0, 1.0, 1.0]))
    else:
        fixed = FixedRegion(box_min=np.array([-1e3, -1e3, -1e3]),
                            box_max=np.array([1e3, 1e3, float(fixed_height)]))
    mesh = TetMesh.from_arrays(nodes, tets, source=f"generator:trunk({variant})")
    _check_cables(mesh, cables, "trunk")
    world = mesh if frame == "world" else mesh.transformed(scale=1e-3, rotation=(90, 0, 0))
    info = {"variant": variant, "frame": frame, "length_mm": float(kz[-1]), "blocks": nb,
            "cables_per_block": counts.tolist(), "ring_vertices": rings,
            "layers": len(z_layers), "axial_spacing_mm": spacing, "cone_layers": ncone,
            **_quality(world)}
    return GeneratedRobot(mesh, cables, fixed, info)


def _check_cables(mesh: TetMesh, cables, generator: str) -> None:
    """Every via point inside an element (the cable model needs it): a generator bug otherwise."""
    for cb in cables:
        idx, _ = mesh.locate(cb.via_points)
        if np.any(idx < 0):
            k = int(np.argmax(idx < 0))
            raise SceneError(f"{generator}: via point {k} of {cb.name} at "
                             f"{cb.via_points[k].round(6).tolist()} lies outside the mesh; "
                             f"raise the resolution or the ring count")


def _ring_loft_disk(boundary: np.ndarray, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a star-shaped polygon (``boundary`` (B, 2), counter-clockwise round the
    origin) by a centre vertex and ``rings - 1`` inner rings at uniform angles, each at the
    fraction k / rings of the boundary's radius in its direction, lofted by angle."""
    ang_b = np.mod(np.arctan2(boundary[:, 1], boundary[:, 0]), 2 * np.pi)
    start = int(np.argmin(ang_b))
    boundary, ang_b = np.roll(boundary, -start, 0), np.roll(ang_b, -start)
    rad_b = np.linalg.norm(boundary, axis=1)
    pts, tris = [np.zeros((1, 2))], []
    prev_ids, prev_ang, count = None, None, 1
    nb = len(boundary)
    for k in range(1, rings + 1):
        if k == rings:
            p, ang = boundary, ang_b
        else:
            n = max(3, int(round(nb * k / rings)))
            ang = ang_b[0] + 2 * np.pi * np.arange(n) / n
            r = np.interp(np.mod(ang, 2 * np.pi), ang_b, rad_b, period=2 * np.pi) * k / rings
            p = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
            ang = np.mod(ang, 2 * np.pi)
        ids = np.arange(count, count + len(p))
        if prev_ids is None:
            tris.extend([[0, ids[m], ids[(m + 1) % len(p)]] for m in range(len(p))])
        else:
            tris.extend(_loft(prev_ids, prev_ang, ids, ang))
        pts.append(p)
        count += len(p)
        prev_ids, prev_ang = ids, ang
    return np.concatenate(pts), np.asarray(tris, dtype=np.int64)


def starfish(*, fingers: int = 5, resolution: float = 1.0, finger_length: float = 400.0,
             finger_width: float = 30.0, slab_height: float = 20.0, tooth_height: float = 20.0,
             teeth: int = 6, body_radius: float = 50.0, body_box=(10.0, 30.0, 40.0),
             cable_height: float = 36.0, via_inset: float = 0.5, frame: str = "world",
             fixed_box=((-0.04, 0.0, -0.0291), (0.0495, 0.0, 0.0471)),
             cable_stiffness: float = 100.0, cable_damping: float = 0.01) -> GeneratedRobot:
    """The paper's starfish gripper (Egg experiment; docs/experiments.md): a body and five toothed
    fingers, one cable per finger.

    Design frame (mm, along +z from z = 0): the body is the convex hull of `fingers` boxes
    `body_box` (radial x tangential x z) centred at `body_radius` and angles ``i 360 / fingers``;
    finger i (same angle) is a slab `finger_length` long from radius `body_radius`,
    `finger_width` wide, z in [0, slab_height], with `teeth` teeth of length
    ``finger_length / (2 teeth)`` on top (z up to slab_height + tooth_height) at radial offsets
    ``1, 3, 5, ...`` tooth lengths. Finger i's cable runs at `cable_height` through the teeth:
    a via point at radius ``body_radius - via_inset``, then at both ends of every tooth,
    `via_inset` inside it (``2 teeth + 1`` via points), ordered from the body outward.

    The mesh is one planar triangulation of the star-shaped footprint (the body's polygon by
    rings, each finger by a grid of quads) extruded through z layers, the upper layers only over
    the body and the teeth; every prism is three tetrahedra.

    **Arguments:**

    - `fingers`, `finger_length`, `finger_width`, `slab_height`, `tooth_height`, `teeth`,
      `body_radius`, `body_box`, `cable_height`, `via_inset`: the geometry above (mm).
    - `resolution`: mesh density factor (> 0). At 1: two cells across a finger, one per tooth
      length along it, two slab layers, one tooth layer, two body rings; each count becomes
      ``ceil(count x resolution)``, so vertex and element counts grow monotonically with it.
    - `frame`: ``"world"`` (default): metres, top face at y = 0 and the teeth below it (the
      design frame scaled by 0.001 and turned +90 degrees about x); ``"design"``: millimetres.
    - `fixed_box`: ``(min, max)`` corners (m, world frame) of the fixed nodes: by default the
      paper's region of the top face.
    - `cable_stiffness`, `cable_damping`: every cable's k (N/m) and b (kg/s).

    **Returns:** a :class:`GeneratedRobot` with cables ``finger0..``; ``info`` as for
    :func:`trunk`.
    """
    if frame not in ("world", "design"):
        raise SceneError(f"starfish frame must be 'world' or 'design', got {frame!r}")
    if not resolution > 0:
        raise SceneError(f"starfish resolution must be > 0, got {resolution}")
    if int(fingers) < 3 or int(teeth) < 1:
        raise SceneError(f"starfish needs fingers >= 3 and teeth >= 1, got {fingers}, {teeth}")
    bx, bw, bh = (float(v) for v in body_box)
    if not (0 < slab_height < bh and abs(slab_height + tooth_height - bh) < 1e-9):
        raise SceneError(f"starfish slab_height + tooth_height ({slab_height} + {tooth_height}) "
                         f"must equal the body height {bh} mm, with 0 < slab_height < {bh}")
    if not slab_height < cable_height < bh:
        raise SceneError(f"starfish cable_height {cable_height} mm must run through the teeth "
                         f"(between {slab_height} and {bh})")
    if abs(bw - finger_width) > 1e-9:
        raise SceneError(f"starfish body_box width {bw} must equal finger_width {finger_width}: "
                         f"the fingers join the body's faces")

    def up(n):
        return max(1, int(np.ceil(n * resolution - 1e-9)))

    nf, w, s = int(fingers), up(2), up(1)
    seg = finger_length / (2 * teeth)               # tooth length
    u_face = body_radius + bx / 2                   # the body's outer face, where fingers leave
    t = np.linspace(-finger_width / 2, finger_width / 2, w + 1)
    # Radial node positions along a finger: the body face, then every tooth end, each interval
    # cut into s cells.
    knots = np.r_[u_face, body_radius + seg * np.arange(1, 2 * teeth + 1)]
    u = np.concatenate([knots[:1]] + [knots[k] + (knots[k + 1] - knots[k]) *
                                      np.arange(1, s + 1) / s for k in range(len(knots) - 1)])
    in_tooth = np.zeros(len(u) - 1, bool)
    for k in range(teeth):
        lo, hi = body_radius + (2 * k + 1) * seg, body_radius + (2 * k + 2) * seg
        in_tooth |= (u[:-1] >= lo - 1e-9) & (u[1:] <= hi + 1e-9)

    # Body polygon: each face (w cells) and the hull edges between faces (up(2) cells).
    gap = up(2)
    rot = [np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
           for a in 2 * np.pi * np.arange(nf) / nf]
    boundary = []
    for i in range(nf):
        face = np.column_stack([np.full(w + 1, u_face), t]) @ rot[i].T
        nxt = np.array([u_face, t[0]]) @ rot[(i + 1) % nf].T
        edge = face[-1] + (nxt - face[-1]) * (np.arange(1, gap) / gap)[:, None]
        boundary.extend([face, edge])
    boundary = np.concatenate(boundary)
    body_pts, body_tris = _ring_loft_disk(boundary, up(2))

    pts, tris, top = [body_pts], [body_tris], [np.ones(len(body_tris), bool)]
    count = len(body_pts)
    key = {tuple(np.round(p, 6)): i for i, p in enumerate(body_pts)}
    for i in range(nf):
        grid = np.stack(np.meshgrid(u, t, indexing="ij"), -1) @ rot[i].T   # (nu, nt, 2)
        ids = np.empty(grid.shape[:2], np.int64)
        new = []
        for a in range(grid.shape[0]):
            for b in range(grid.shape[1]):
                k = tuple(np.round(grid[a, b], 6))
                if k not in key:
                    key[k] = count
                    count += 1
                    new.append(grid[a, b])
                ids[a, b] = key[k]
        pts.append(np.asarray(new).reshape(-1, 2))
        for a in range(len(u) - 1):
            for b in range(w):
                p00, p10, p01, p11 = ids[a, b], ids[a + 1, b], ids[a, b + 1], ids[a + 1, b + 1]
                # Alternate the quads' diagonals so the finger is symmetric about its axis.
                if (b < w / 2) == (a % 2 == 0):
                    tris.append([[p00, p10, p11], [p00, p11, p01]])
                else:
                    tris.append([[p00, p10, p01], [p10, p11, p01]])
                top.append(np.full(2, in_tooth[a]))
    pts = np.concatenate(pts)
    tris = np.concatenate([np.asarray(x).reshape(-1, 3) for x in tris])
    top = np.concatenate(top)

    z_layers = np.r_[np.linspace(0, slab_height, up(2) + 1),
                     np.linspace(slab_height, bh, up(1) + 1)[1:]]
    upper = z_layers[1:] > slab_height + 1e-9
    active = np.where(upper[None, :], top[:, None], True)
    L = len(z_layers)
    nodes, tets, _, _ = _extrude(np.broadcast_to(pts, (L, *pts.shape)), z_layers, tris, active)

    cables = []
    u_via = [body_radius - via_inset]
    for k in range(teeth):
        u_via += [body_radius + (2 * k + 1) * seg + via_inset,
                  body_radius + (2 * k + 2) * seg - via_inset]
    for i in range(nf):
        xy = np.column_stack([u_via, np.zeros(len(u_via))]) @ rot[i].T
        cables.append(Cable(f"finger{i}", np.column_stack([xy, np.full(len(xy), cable_height)]),
                            cable_stiffness, cable_damping))
    lo, hi = (np.asarray(v, float) for v in fixed_box)
    if frame == "world":
        nodes = _design_to_world(nodes)
        cables = [Cable(cb.name, _design_to_world(cb.via_points), cb.stiffness, cb.damping)
                  for cb in cables]
        fixed = FixedRegion(box_min=lo, box_max=hi)
    else:
        # World (x, y, z) is design (x, -z, y) / 1000.
        fixed = FixedRegion(box_min=np.array([lo[0], lo[2], -hi[1]]) * 1e3,
                            box_max=np.array([hi[0], hi[2], -lo[1]]) * 1e3)
    mesh = TetMesh.from_arrays(nodes, tets, source="generator:starfish")
    _check_cables(mesh, cables, "starfish")
    if not fixed.mask(mesh).any():
        raise SceneError(f"starfish fixed_box {fixed_box} holds no node; widen it")
    world = mesh if frame == "world" else mesh.transformed(scale=1e-3, rotation=(90, 0, 0))
    info = {"frame": frame, "fingers": nf, "teeth": teeth, "cells_across": w,
            "cells_per_tooth": s, "layers": L, "fixed_nodes": int(fixed.mask(mesh).sum()),
            **_quality(world)}
    # Finger i: the nodes beyond the body's outer face within the finger's angular sector.
    fp = nodes if frame == "design" else nodes[:, [0, 2]] * 1e3  # design (x, y), mm
    fp = fp[:, :2]
    radial = np.hypot(fp[:, 0], fp[:, 1])
    sector = np.rint(np.arctan2(fp[:, 1], fp[:, 0]) / (2 * np.pi / nf)).astype(int) % nf
    beyond = radial > u_face + 1e-6
    parts = {f"finger{i}": np.flatnonzero(beyond & (sector == i)) for i in range(nf)}
    return GeneratedRobot(mesh, cables, fixed, info, parts)
