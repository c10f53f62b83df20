"""``dl/dp`` from several simulator-renderer pairs (and central finite differences), compared.

Hard rasterization has no silhouette gradient (which triangle wins a pixel is piecewise
constant in the vertices), so finite differences agree with the analytic gradient only where the
robot's outline does not sweep over pixels where it matters: the shipped ``gradcheck`` scene
places the target inside the robot, so every pixel of its rig sees the robot and the loss is
smooth in p. With ``coverage="smooth"`` (docs/rendering.md) the loss is continuous and piecewise
smooth in p on any scene, and the analytic gradient is its derivative.
"""

from __future__ import annotations

import numpy as np

from cablegrad.errors import InputError


def relative_difference(a, b) -> float:
    """``max_i |a_i - b_i| / max_i |b_i|`` (norm-wise, so near-zero components do not blow up)."""
    a, b = np.ravel(a), np.ravel(b)
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    return float(np.max(np.abs(a - b)) / max(scale, 1e-30)) if a.size else 0.0


def with_coverage(scene, coverage: str):
    """`scene` with ``[render] coverage`` set to `coverage` (``"hard"`` or ``"smooth"``)."""
    import dataclasses

    from cablegrad.scene.model import RenderSettings
    from cablegrad.settings import check_value, schema_of

    check_value("coverage", schema_of(RenderSettings)["coverage"], coverage, error=InputError)
    return dataclasses.replace(scene, render=dataclasses.replace(scene.render,
                                                                 coverage=coverage))


def gradcheck(scene, *, simulators=None, renderers=None, fd: bool = False, p=None,
              eps: float = 5e-3, objective: str | None = None, device: str | None = None,
              pipeline_options: dict | None = None, coverage: str | None = None) -> dict:
    """The gradient with every requested pair, and with ``fd`` central finite differences.

    **Arguments:**

    - `scene`: the :class:`cablegrad.Scene`.
    - `simulators`, `renderers`: lists of registered names (default: every one whose framework
      is installed).
    - `fd`: also compute central differences, step `eps`, of the loss of the first pair of
      each physics (the simulator class's ``physics`` label).
    - `p`: the pull ratios to check at (default 0.3 for every cable; ``(C,)`` or ``(K, C)``).
    - `objective`, `device`: as for :class:`cablegrad.Pipeline`.
    - `coverage`: ``"hard"`` or ``"smooth"`` in place of the scene's ``[render] coverage``
      (None: the scene's). Renderers that cannot render it are refused where named and left
      out (listed under ``"skipped"``) where `renderers` is None.

    **Returns:** ``{"p", "coverage", "pairs": [{"simulator", "renderer", "physics",
    "coverage", "loss", "grad"}...], "skipped": [{"renderer", "why"}...], "groups":
    [{"physics", "reference", "pair_rel_diff", "fd", "fd_rel_diff"}...], "fd", "reference",
    "pair_rel_diff", "fd_rel_diff", "between_physics_rel_diff", "max_rel_diff"}``; each pair's
    coverage is the one its renderer rendered. Pairs are compared within their physics (a
    group): against its first pair (``pair_rel_diff``) and its finite differences
    (``fd_rel_diff``), by :func:`relative_difference`; the top-level ``pair_rel_diff``,
    ``fd_rel_diff`` and ``max_rel_diff`` are the largest over the groups, ``fd`` and
    ``reference`` the first group's; ``between_physics_rel_diff`` gives each other physics'
    first gradient against the first pair's, for information (different physics is a
    different loss).
    """
    from cablegrad.chain.pipeline import Pipeline, check_coverage
    from cablegrad.plugin.registry import framework_available, lookup, registered

    def names(kind, given):
        if given:
            for n in given:
                lookup(kind, n)  # unknown names list the known ones
            return list(given)
        found = [n for n, cls in registered(kind).items()
                 if framework_available(getattr(cls, "framework", "numpy"))]
        if not found:
            raise InputError(f"no {kind} with an installed framework is registered; "
                             f"`cablegrad plugins` lists them")
        return found

    if coverage is not None:
        scene = with_coverage(scene, coverage)
    sims, rens = names("simulators", simulators), names("renderers", renderers)
    skipped = []
    if not renderers:  # the installed ones: those that cannot render the coverage sit out
        for r in list(rens):
            try:
                check_coverage(lookup("renderers", r), r, scene.render.coverage, {})
            except InputError as exc:
                rens.remove(r)
                skipped.append({"renderer": r, "why": str(exc)})
        if not rens:
            raise InputError(skipped[0]["why"])
    if not (np.isfinite(eps) and eps > 0):
        raise InputError(f"finite-difference step must be > 0, got {eps!r}")
    p = np.full(scene.num_cables, 0.3) if p is None else np.asarray(p, dtype=np.float64)
    pairs, pipes = [], []
    for s in sims:
        physics = getattr(lookup("simulators", s), "physics", "cablegrad")
        for r in rens:
            pipe = Pipeline(scene, simulator=s, renderer=r, objective=objective, device=device,
                            **(pipeline_options or {}))
            loss, grad = pipe.value_and_grad(p)
            pairs.append({"simulator": s, "renderer": r, "physics": physics,
                          "coverage": pipe.coverage, "loss": loss, "grad": grad.tolist()})
            pipes.append(pipe)
    # Pairs are compared within one physics (the simulator class's `physics` label): a
    # resting pose or another damping model is a different loss, not a wrong gradient.
    groups, refs = [], []
    # docs/physics.md's own model first: the others are read against it.
    order = sorted(dict.fromkeys(q["physics"] for q in pairs), key=lambda x: x != "cablegrad")
    for physics in order:
        members = [i for i, q in enumerate(pairs) if q["physics"] == physics]
        ref = np.asarray(pairs[members[0]]["grad"])
        refs.append(ref)
        group = {"physics": physics,
                 "reference": {"simulator": pairs[members[0]]["simulator"],
                               "renderer": pairs[members[0]]["renderer"]},
                 "pair_rel_diff": max([relative_difference(pairs[i]["grad"], ref)
                                       for i in members[1:]], default=0.0),
                 "fd": None, "fd_rel_diff": None}
        if fd:
            g = _central_differences(pipes[members[0]], p, eps)
            group["fd"] = g.tolist()
            group["fd_rel_diff"] = max(relative_difference(pairs[i]["grad"], g)
                                       for i in members)
        groups.append(group)
    first = groups[0]
    out = {"p": p.tolist(), "coverage": scene.render.coverage, "pairs": pairs,
           "skipped": skipped, "groups": groups, "fd": first["fd"],
           "reference": first["reference"],
           "pair_rel_diff": max(g["pair_rel_diff"] for g in groups),
           "fd_rel_diff": (max(g["fd_rel_diff"] for g in groups) if fd else None),
           # How far the other physics' gradients are from the first's: shown, not checked.
           "between_physics_rel_diff": {
               g["physics"]: relative_difference(ref, refs[0])
               for g, ref in zip(groups[1:], refs[1:], strict=True)}}
    out["max_rel_diff"] = max(out["pair_rel_diff"], out["fd_rel_diff"] or 0.0)
    return out


def _central_differences(pipe, p: np.ndarray, eps: float) -> np.ndarray:
    """Central differences of `pipe`'s loss at `p`, step `eps` (one-sided where p - eps < 0,
    so p stays >= 0)."""
    g = np.zeros_like(p)
    for i in np.ndindex(p.shape):
        step = np.zeros_like(p)
        step[i] = eps
        lo = np.maximum(p - step, 0.0)
        hi = p + step
        g[i] = (pipe.loss(hi) - pipe.loss(lo)) / float((hi - lo)[i])
    return g
