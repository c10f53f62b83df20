"""The paper's depth-image objectives (equations 4 to 7), written once over the Python array API.

For an object with an interior camera rig, the robot's depth ``I_r`` (``(T, V, H, W)``) and the
object's own depth ``I_s`` (``(V, H, W)``) give the distance measure (equation 4)

    Delta = max(I_r - I_s, 0)   where both robot and object cover the pixel, else 0,

the gap between the robot and the object's surface along each pixel's ray. Then

- ``grip(r, s) = 1 / (|T| |V|) sum_t sum_v mean_pixels Delta(r, s, t, v)`` (equation 5),
- ``avoid(r, q) = -grip(r, q)`` for an obstacle ``q`` (equation 6),
- ``combined = alpha grip(r, s) + (1 - alpha) / |Q| sum_q avoid(r, q)`` (equation 7),
- ``reach`` is grip on the target (the paper's Reach task, a ball to touch).

`avoid` and `combined` take an optional ``margin`` (metres; default none, the paper's terms): an
obstacle's gap then enters as the hinge ``min(Delta, margin) - margin`` on the pixels both cover
(0 elsewhere), so its term is a penalty ``margin - Delta >= 0`` where the robot is seen within
the margin and 0 beyond it: it neither rewards distance (the paper's term grows without bound
with it) nor the robot covering more of the obstacle's views (not in the paper). With
``push_out = true`` the obstacles' gap is signed instead of clipped at 0: where the robot is seen
inside an obstacle (``I_r < I_s``) the term grows with the depth ``I_s - I_r``, so a robot
inside is pushed out (equation 4 gives no gradient there; not in the paper either).
``combined`` also takes ``target_frames = N``: the grip term then averages only the last N loss
frames (where the robot should have arrived) while the obstacle terms keep every frame (where it
must never be).

**Unseen gap (not in the paper; issue 29).** Equation 4 counts a pixel only where both the
robot and the object are seen, so a robot seen in fewer of the target's pixels scores lower and
a robot out of view scores 0: leaving the view lowers the loss. With ``unseen_gap = D`` (metres;
``grip``, ``reach`` and ``combined``) every pixel where the target is seen costs, instead of
``Delta``,

    D Delta / (D + Delta)   where the robot is seen too,   D   where it is not,

so no pixel costs more than an unseen one, a robot out of the target's view (or past the far
clip) scores the most, ``D``, and a robot touching the target (``Delta = 0``) the least; small
gaps cost about ``Delta``, as in the paper. With fractional coverage a pixel costs
``c_s (c_r D Delta / (D + Delta) + (1 - c_r) D)``, whose derivative in the robot's coverage,
``c_s (D Delta / (D + Delta) - D) <= 0``, is the gradient towards covering more of the target.
With hard coverage the unseen pixels carry no gradient (the mask does not), but the loss,
which multi-start and ``result = "best"`` compare, still ranks them. ``target_frames`` (also an
option of ``grip`` and ``reach``) restricts the target term to the last loss frames, where the
tasks are checked. Obstacle terms are unchanged. docs/experiments.md ("Objectives whose minimum
is the task") gives the measurements behind the form and the alternatives tried.

With ``seen_gap = "clipped"`` a seen pixel costs ``min(Delta, D)`` instead (unseen pixels
still ``D``): the paper's gap and depth derivative (1) up to ``D``, nothing beyond. Where every
seen gap is below ``D`` (``D`` at least the cameras' far clip, for example) the hard-coverage
gradient is then exactly the paper's and only the loss's value changes: an unseen pixel counts
as if the robot were at distance ``D``. The coverage derivative is ``c_s (min(Delta, D) - D)
<= 0``, as for the saturated form.

**Inside terms (not in the paper; issue 29).** Equation 4 clips the gap at 0, so a robot seen
inside an object (``I_r < I_s``: its surface between the camera and the object's) costs what
touching does. With ``inside_weight = k`` (``grip``, ``reach``, ``combined``: on the targets)
each such target pixel adds ``k c_r c_s (I_s - I_r)``: pressing into the target costs k per
metre of depth. ``combined`` takes ``obstacle_inside_weight = k`` and ``avoid`` ``inside_weight
= k`` for the obstacles: each obstacle pixel where the robot is seen inside adds ``k c_r c_s
(I_s - I_r)`` times the obstacle's weight ``(1 - alpha) / |Q|`` as a cost (whatever the
obstacle term's own sign), so passing through an obstacle costs on the scale of the target's
``unseen_gap`` (``k = unseen_gap / margin`` charges a pixel seen a margin deep inside ``D``,
what an unseen target pixel is charged before the terms' weights). The depth derivative is
``-k`` times the weight there, the coverage derivative ``k c_s (I_s - I_r)``.

The paper has one target; with several targets, the target term is their mean. ``combined``
with no obstacle is ``alpha grip`` (the paper's sum over an empty Q is taken as 0), and
``avoid`` alone averages over every obstacle.

The code uses ``array_api_compat.array_namespace`` on the images, so one implementation serves
numpy, PyTorch and JAX arrays on any device; the loss comes back as a 0-d array of the images'
framework and the VJP as arrays of that framework. Where ``I_r == I_s`` exactly, the VJP takes
the subgradient 0.

**Fractional coverage.** With a renderer in smooth coverage mode the masks are coverages
``c_r, c_s`` in [0, 1] (docs/rendering.md), and equation 4 becomes, per pixel,
``c_r c_s Delta`` with ``Delta`` computed as above on the pixels both cover a little
(``c_r c_s > 0``): the pixel counts in proportion to how much of it both cover, and with
coverages 0 or 1 it is the paper's term exactly. The hinge, the signed gap and
``target_frames`` apply to ``Delta`` as before. The depth derivative is then ``c_r c_s`` times
the hard one, and :meth:`coverage_vjp` gives the derivative in the robot's coverage,
``c_s Delta`` times the object's weight over its pixel count. Boolean masks carry no gradient.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import array_api_compat
import numpy as np

from cablegrad.errors import InputError
from cablegrad.plugin.interfaces import ObjectImages, Objective
from cablegrad.settings import option

_MARGIN_DOC = ("distance in metres within which an obstacle's gap enters as a hinge penalty, "
               "costing nothing beyond it; leave it out for the paper's unbounded term")
_PUSH_OUT_DOC = ("sign each obstacle's gap, so that a robot seen inside an obstacle is pushed "
                 "out; equation 4 gives no gradient there")
_UNSEEN_GAP_DOC = ("gap D (m) that a target pixel costs where the robot is not seen; seen "
                   "pixels cost their gap saturated at D, D gap / (D + gap), so leaving the "
                   "target's view never lowers the loss; leave it out for the paper's equation "
                   "4 (unseen pixels cost 0)")

_SEEN_GAP_DOC = ("with unseen_gap D: how a seen target pixel's gap is limited at D, 'saturated' "
                 "(D gap / (D + gap), smooth, weighing far pixels less) or 'clipped' (min(gap, "
                 "D): the paper's gap and gradient up to D, nothing beyond)")

_INSIDE_WEIGHT_DOC = ("weight k (per metre of depth) of the target pixels where the robot "
                      "is seen inside the target: each costs k times the depth inside, "
                      "(I_s - I_r), so pressing into the target costs; leave it out for the "
                      "paper's equation 4 (pressing in costs nothing)")

_OBSTACLE_INSIDE_DOC = ("weight k of the obstacle pixels where the robot is seen inside an "
                        "obstacle: each costs k times the depth inside, (I_s - I_r), on top of "
                        "the obstacle's term, so passing through an obstacle costs on the scale "
                        "of the target's unseen_gap; leave it out for the paper's term")

_TARGET_FRAMES_DOC = ("how many of the last loss frames the grip term averages, where the robot "
                      "should have arrived; leave it out to use every frame")


@dataclass(frozen=True)
class GripOptions:
    """The options of the ``grip`` and ``reach`` objectives (module docstring)."""

    unseen_gap: float | None = option(None, kind="positive", optional=True,
                                      doc=_UNSEEN_GAP_DOC)
    target_frames: int | None = option(None, kind="posint", optional=True,
                                       doc=_TARGET_FRAMES_DOC)
    seen_gap: str = option("saturated", kind="str", choices=("saturated", "clipped"),
                           doc=_SEEN_GAP_DOC)
    inside_weight: float | None = option(None, kind="positive", optional=True,
                                         doc=_INSIDE_WEIGHT_DOC)


@dataclass(frozen=True)
class AvoidOptions:
    """The options of the ``avoid`` objective (module docstring)."""

    margin: float | None = option(None, kind="positive", optional=True, doc=_MARGIN_DOC)
    push_out: bool = option(False, kind="bool", doc=_PUSH_OUT_DOC)
    inside_weight: float | None = option(None, kind="positive", optional=True,
                                         doc=_OBSTACLE_INSIDE_DOC)


@dataclass(frozen=True)
class CombinedOptions:
    """The options of the ``combined`` objective (module docstring)."""

    alpha: float = option(0.7, kind="fraction",
                          doc="the weight of grip against avoid in equation 7; 1 - alpha "
                              "weighs the mean avoid term")
    margin: float | None = option(None, kind="positive", optional=True, doc=_MARGIN_DOC)
    push_out: bool = option(False, kind="bool", doc=_PUSH_OUT_DOC)
    target_frames: int | None = option(None, kind="posint", optional=True,
                                       doc=_TARGET_FRAMES_DOC)
    unseen_gap: float | None = option(None, kind="positive", optional=True,
                                      doc=_UNSEEN_GAP_DOC)
    seen_gap: str = option("saturated", kind="str", choices=("saturated", "clipped"),
                           doc=_SEEN_GAP_DOC)
    inside_weight: float | None = option(None, kind="positive", optional=True,
                                         doc=_INSIDE_WEIGHT_DOC)
    obstacle_inside_weight: float | None = option(None, kind="positive", optional=True,
                                                  doc=_OBSTACLE_INSIDE_DOC)


@dataclass(frozen=True)
class _GapResiduals:
    """What :meth:`_DepthGapObjective.vjp` needs of one forward: per contributing object, the
    pixels where its term's derivative in the robot's depth is nonzero, that derivative (the
    object's weight over its pixel count) and the depth's dtype; with fractional coverage, also
    the per-pixel weight ``c_r c_s`` (the depth derivative's factor) and ``c_s Delta`` (the
    derivative in the robot's coverage), else None."""

    terms: dict[str, tuple[Any, float, Any]]
    coverage: dict[str, tuple[Any, Any]] | None = None


def _namespace(*arrays):
    return array_api_compat.array_namespace(*arrays)


class _DepthGapObjective(Objective):
    """Shared machinery: a weighted sum of per-object mean gaps, with its explicit VJP.

    Subclasses say which objects enter and with which weight in :meth:`weights`.
    """

    framework = "any"
    name = "depth-gap"

    def weights(self, images: Mapping[str, ObjectImages]) -> dict[str, float]:
        """``{object name: weight}`` of each object's mean gap in the loss (signs included)."""
        raise NotImplementedError

    def clip(self, image: ObjectImages) -> float | None:
        """The margin of this object's hinge penalty (None: the plain gap, as the paper)."""
        return None

    def signed(self, image: ObjectImages) -> bool:
        """Whether this object's gap is signed (negative inside) instead of clipped at 0."""
        return False

    def last_frames(self, image: ObjectImages) -> int | None:
        """How many of the last loss frames this object's term averages (None: all)."""
        return None

    def unseen(self, image: ObjectImages) -> float | None:
        """The gap ``D`` a pixel of this object costs where the robot is not seen, at which
        seen gaps saturate (None: the paper's term, unseen pixels cost 0)."""
        return None

    def inside_weight(self, image: ObjectImages) -> float | None:
        """The weight ``k`` of the depth at which the robot is seen inside this object (a
        pixel costs ``k (I_s - I_r)`` there; None: nothing, as the paper)."""
        return None

    def seen_limit(self, image: ObjectImages) -> str:
        """How a seen pixel's gap is limited at the unseen gap: ``"saturated"`` or
        ``"clipped"`` (module docstring)."""
        return "saturated"

    @staticmethod
    def _need(images, role: str, objective: str) -> list[str]:
        names = [n for n, im in images.items() if im.role == role]
        if not names:
            held = ", ".join(f"{n} ({im.role})" for n, im in images.items()) or "no object"
            raise InputError(
                f"objective {objective!r} needs at least one object with role = {role!r} and a "
                f"camera rig, but the images hold {held}; add an [[objects]] entry with "
                f"role = \"{role}\" to the scene (or pick another objective)")
        return names

    def _check(self, images: Mapping[str, ObjectImages]) -> None:
        opts = getattr(self, "options", None)
        if getattr(opts, "seen_gap", "saturated") != "saturated" and \
                getattr(opts, "unseen_gap", None) is None:
            raise InputError(f"objective {self.name!r}: seen_gap = {opts.seen_gap!r} limits "
                             f"seen gaps at unseen_gap, which is not set; add unseen_gap = D "
                             f"(metres) to the objective's options, or leave seen_gap out")
        if not isinstance(images, Mapping) or not images:
            raise InputError(f"objective {self.name!r} expects a non-empty mapping "
                             f"{{object name: ObjectImages}}, got {type(images).__name__}")
        for name, im in images.items():
            if not isinstance(im, ObjectImages):
                raise InputError(f"images[{name!r}] must be a cablegrad.ObjectImages, got "
                                 f"{type(im).__name__}")
            rd, rm, od, om = im.robot_depth, im.robot_mask, im.object_depth, im.object_mask
            if len(rd.shape) != 4 or tuple(rm.shape) != tuple(rd.shape) or \
                    tuple(od.shape) != tuple(rd.shape[1:]) or tuple(om.shape) != tuple(od.shape):
                raise InputError(
                    f"images[{name!r}]: expected robot depth and mask (T, V, H, W) and object "
                    f"depth and mask (V, H, W); got robot {tuple(rd.shape)}, {tuple(rm.shape)} "
                    f"and object {tuple(od.shape)}, {tuple(om.shape)}")

    @staticmethod
    def fractional(im: ObjectImages) -> bool:
        """Whether the images carry fractional (smooth) coverage rather than boolean masks."""
        return any(not _is_bool(m) for m in (im.robot_mask, im.object_mask))

    @staticmethod
    def coverage_weight(im: ObjectImages):
        """``c_r c_s`` per pixel ``(T, V, H, W)``: the robot's coverage times the object's, each
        a fraction in [0, 1] (a boolean mask counts as 0 or 1)."""
        rd = im.robot_depth
        xp = _namespace(rd)
        return (xp.astype(im.robot_mask, rd.dtype)
                * xp.astype(im.object_mask, rd.dtype)[None, ...])

    @classmethod
    def signed_gap(cls, im: ObjectImages):
        """``(I_r - I_s, covered)`` where both cover the pixel (0 elsewhere), negative where the
        robot is seen inside the object, and the boolean set of such pixels (with fractional
        coverage: where both coverages are > 0)."""
        rd = im.robot_depth
        xp = _namespace(rd)
        diff = rd - xp.astype(im.object_depth, rd.dtype)[None, ...]
        if cls.fractional(im):
            covered = cls.coverage_weight(im) > 0
        else:
            covered = xp.logical_and(im.robot_mask, im.object_mask[None, ...])
        return xp.where(covered, diff, xp.zeros_like(diff)), covered

    @classmethod
    def gap(cls, im: ObjectImages):
        """``(Delta, positive)``: equation 4's distance measure ``(T, V, H, W)`` and the boolean
        set of pixels where it is > 0 (where its derivative in the robot's depth is 1)."""
        return _clipped_at_zero(*cls.signed_gap(im))

    @classmethod
    def mean_gap(cls, im: ObjectImages):
        """``1 / (|T| |V|) sum_t sum_v mean_pixels Delta``: the mean over every pixel of every
        view and frame, as a 0-d array."""
        delta, _ = cls.gap(im)
        xp = _namespace(delta)
        if cls.fractional(im):
            delta = delta * cls.coverage_weight(im)
        return xp.sum(delta) / _count(delta)

    def forward(self, images: Mapping[str, ObjectImages]) -> tuple[Any, _GapResiduals]:
        """The loss (see the module docstring).

        **Arguments:**

        - `images`: ``{object name: ObjectImages}`` for every object with a camera rig.

        **Returns:** ``(loss, residuals)``: a 0-d array of the images' framework, and what
        :meth:`vjp` needs of this evaluation.
        """
        self._check(images)
        weights = self.weights(images)
        loss = None
        terms, coverage = {}, {}
        for name, w in weights.items():
            signed, covered = self.signed_gap(images[name])
            xp = _namespace(signed)
            fractional = self.fractional(images[name])
            delta, positive = ((signed, covered) if self.signed(images[name]) else
                               _clipped_at_zero(signed, covered))
            margin = self.clip(images[name])
            if margin is not None:
                # Hinge: Delta - margin where the robot is seen within the margin, else 0, so
                # neither distance beyond it nor covering more of the views lowers the loss.
                within = xp.logical_and(covered, delta < margin)
                delta = xp.where(within, delta - margin, xp.zeros_like(delta))
                positive = xp.logical_and(positive, within)
            count = _count(delta)
            n_last, T = self.last_frames(images[name]), delta.shape[0]
            keep = None
            if n_last is not None and n_last < T:
                keep = xp.asarray(np.arange(T).reshape(T, 1, 1, 1) >= T - n_last,
                                  device=array_api_compat.device(delta))
                delta = xp.where(keep, delta, xp.zeros_like(delta))
                positive = xp.logical_and(positive, keep)
                count = count // T * n_last
            unseen = self.unseen(images[name])
            if unseen is not None:
                term, (entry, cov) = self._unseen_term(images[name], delta, positive, keep,
                                                       unseen, w / count)
            elif fractional:
                # Equation 4 with coverage fractions: each pixel's gap weighs c_r c_s.
                im = images[name]
                weight = self.coverage_weight(im)
                term = xp.sum(delta * weight) * (w / count)
                entry = (positive, w / count, delta.dtype)
                cov = (weight, delta * xp.astype(im.object_mask, delta.dtype)[None])
            else:
                term = xp.sum(delta) * (w / count)
                entry, cov = (positive, w / count, delta.dtype), None
            k = self.inside_weight(images[name])
            if k is not None:
                # A cost whatever the object's sign: an obstacle's weight w is negative.
                extra, entry, cov = self._inside_term(images[name], signed, covered, keep,
                                                      k if w >= 0 else -k, w / count, entry,
                                                      cov)
                term = term + extra
            loss = term if loss is None else loss + term
            terms[name] = entry
            if cov is not None:
                coverage[name] = cov
        return loss, _GapResiduals(terms, coverage or None)

    def _inside_term(self, im: ObjectImages, signed, covered, keep, k: float, scale: float,
                     entry, cov):
        """The inside term ``k c_r c_s max(I_s - I_r, 0)`` summed over the (kept) pixels, times
        `scale`, and the object's residuals `entry` and `cov` with its derivatives added: in
        the robot's depth ``-k`` (times ``c_r c_s``), in its coverage ``k c_s (I_s - I_r)``."""
        xp = _namespace(signed)
        dtype = signed.dtype
        inside = xp.logical_and(covered, signed < 0)
        if keep is not None:
            inside = xp.logical_and(inside, keep)
        depth_in = xp.where(inside, -signed, xp.zeros_like(signed))
        both = (self.coverage_weight(im) if self.fractional(im) else xp.astype(
            xp.logical_and(im.robot_mask, im.object_mask[None, ...]), dtype))
        term = k * xp.sum(both * depth_in) * scale
        slope, entry_scale, _ = entry
        # The entries' slopes are per unit of `entry_scale`; the inside term's is -k per `scale`.
        slope = xp.astype(slope, dtype) - xp.astype(inside, dtype) * (k * scale / entry_scale)
        if cov is not None:
            weight, d_cover = cov
            cov = (weight, d_cover + xp.astype(im.object_mask, dtype)[None] * depth_in
                   * (k * scale / entry_scale))
        return term, (slope, entry_scale, dtype), cov

    def _unseen_term(self, im: ObjectImages, delta, positive, keep, unseen: float,
                     scale: float):
        """One object's term with an unseen gap ``D``: per pixel ``c_s (c_r s + (1 - c_r) D)``
        with ``s = D Delta / (D + Delta)`` (hard coverage: ``c`` in {0, 1}), times `scale`;
        with its residuals ``((depth factor, scale, dtype), coverage residuals or None)``."""
        xp = _namespace(delta)
        dtype = delta.dtype
        object_cover = xp.astype(im.object_mask, dtype)[None, ...]
        if self.fractional(im):
            both = self.coverage_weight(im)
        else:
            both = xp.astype(xp.logical_and(im.robot_mask, im.object_mask[None, ...]), dtype)
        frames = (xp.ones_like(delta) if keep is None else xp.astype(keep, dtype)
                  * xp.ones_like(delta))
        missing = (object_cover - both) * frames
        if self.seen_limit(im) == "clipped":
            # s = min(Delta, D): slope 1 below D, 0 from D on (the subgradient 0 at the kink).
            below = xp.logical_and(positive, delta < unseen)
            saturated = xp.where(below, delta, xp.zeros_like(delta) + unseen)
            saturated = xp.where(positive, saturated, xp.zeros_like(delta))
            slope = xp.astype(below, dtype)
        else:
            saturated = delta * (unseen / (unseen + delta))
            # d s / d Delta = D^2 / (D + Delta)^2 where Delta > 0 (Delta is 0 outside the kept
            # frames and the covered pixels, where `positive` is false).
            slope = xp.astype(positive, dtype) * (unseen / (unseen + delta)) ** 2
        term = (xp.sum(both * saturated) + unseen * xp.sum(missing)) * scale
        if not self.fractional(im):
            return term, ((slope, scale, dtype), None)
        # The derivative in c_r: c_s (s - D) on the kept frames.
        return term, ((slope, scale, dtype), (both, object_cover * (saturated - unseen) * frames))

    def vjp(self, residuals: _GapResiduals, g: Any = 1.0) -> dict[str, Any]:
        """The gradient of ``g * loss`` with respect to each contributing object's robot depth,
        for the forward that returned `residuals` (usable for any number of VJPs).

        **Arguments:**

        - `residuals`: what :meth:`forward` returned beside the loss.
        - `g`: the incoming scalar cotangent (a number or a 0-d array).

        **Returns:** ``{object name: (T, V, H, W) array}`` for each object that enters the loss;
        objects left out have zero gradient.
        """
        if not isinstance(residuals, _GapResiduals):
            raise InputError(f"objective {self.name!r}: vjp takes the residuals that forward "
                             f"returned (loss, residuals = objective.forward(images); then "
                             f"vjp(residuals, g)), got {type(residuals).__name__}")
        g = float(g)
        out = {}
        fractional = residuals.coverage or {}
        for name, (positive, scale, dtype) in residuals.terms.items():
            xp = _namespace(positive)
            out[name] = xp.astype(positive, dtype) * (g * scale)
            if name in fractional:
                out[name] = out[name] * fractional[name][0]
        return out

    def coverage_vjp(self, residuals: _GapResiduals, g: Any = 1.0) -> dict[str, Any]:
        """The gradient of ``g * loss`` with respect to each contributing object's robot
        coverage, for the forward that returned `residuals`: ``{object name: (T, V, H, W)}``,
        empty when the masks were boolean (hard coverage, which has no gradient).

        Per pixel the loss holds ``scale c_r c_s Delta``, so this is ``g scale c_s Delta``.
        """
        if not isinstance(residuals, _GapResiduals):
            raise InputError(f"objective {self.name!r}: coverage_vjp takes the residuals that "
                             f"forward returned, got {type(residuals).__name__}")
        g = float(g)
        return {name: gap_times_object * (g * residuals.terms[name][1])
                for name, (_, gap_times_object) in (residuals.coverage or {}).items()}


def _clipped_at_zero(signed, covered):
    """Equation 4's ``max(I_r - I_s, 0)`` from the signed gap, and where it is > 0."""
    xp = _namespace(signed)
    positive = xp.logical_and(covered, signed > 0)
    return xp.where(positive, signed, xp.zeros_like(signed)), positive


def _is_bool(a) -> bool:
    dtype = getattr(a, "dtype", None)
    return dtype is not None and str(dtype).split(".")[-1] == "bool"


def _count(a) -> int:
    n = 1
    for s in a.shape:
        n *= int(s)
    return n


class Grip(_DepthGapObjective):
    """Grip the target: the mean gap between the robot and each target (equation 5).

    **Arguments:**

    - `unseen_gap`: optional; the gap ``D`` (m) a target pixel costs where the robot is not
      seen, seen gaps saturating at it (module docstring); leave it out for equation 5.
    - `target_frames`: optional; the term averages only the last this many loss frames.
    - `seen_gap`: with `unseen_gap`, ``"saturated"`` or ``"clipped"`` (module docstring).
    - `inside_weight`: optional; a pixel where the robot is seen inside the target adds this
      times the depth inside (module docstring, "Inside terms").

    Several targets enter with equal weight (their mean).
    """

    name = "grip"
    Options = GripOptions

    def last_frames(self, image):
        return self.options.target_frames if image.role == "target" else None

    def unseen(self, image):
        return self.options.unseen_gap if image.role == "target" else None

    def seen_limit(self, image):
        return self.options.seen_gap

    def inside_weight(self, image):
        return self.options.inside_weight if image.role == "target" else None

    def weights(self, images):
        targets = self._need(images, "target", self.name)
        return {n: 1.0 / len(targets) for n in targets}


class Reach(Grip):
    """Reach the target: grip on the target ball (the paper's Reach task, equation 5), with
    grip's options."""

    name = "reach"


class _ObstacleMargin:
    """The ``margin`` and ``push_out`` options of the obstacle terms (module docstring)."""

    def clip(self, image):
        return self.options.margin if image.role == "obstacle" else None

    def signed(self, image):
        return self.options.push_out and image.role == "obstacle"


class Avoid(_ObstacleMargin, _DepthGapObjective):
    """Avoid the obstacles: minus the mean gap to each obstacle, averaged over obstacles
    (equation 6).

    **Arguments:**

    - `margin`: optional; each obstacle's term becomes a hinge penalty within this distance (m),
      see the module docstring.
    - `push_out`: sign each obstacle's gap, so a robot seen inside is pushed out (docstring).
    - `inside_weight`: optional; a pixel where the robot is seen inside an obstacle costs this
      times the depth inside (module docstring, "Inside terms").
    """

    name = "avoid"
    Options = AvoidOptions

    def inside_weight(self, image):
        return self.options.inside_weight if image.role == "obstacle" else None

    def weights(self, images):
        obstacles = self._need(images, "obstacle", self.name)
        return {n: -1.0 / len(obstacles) for n in obstacles}


class Combined(_ObstacleMargin, _DepthGapObjective):
    """Grip the target while avoiding the obstacles (equation 7).

    **Arguments:**

    - `alpha`: the weight of the grip term, in [0, 1]; ``1 - alpha`` weighs the mean avoid term.
    - `margin`: optional; each obstacle's term becomes a hinge penalty within this distance (m),
      see the module docstring.
    - `push_out`: sign each obstacle's gap, so a robot seen inside is pushed out (docstring).
    - `target_frames`: optional; the grip term averages only the last this many loss frames.
    - `unseen_gap`: optional; the grip term's cost ``D`` (m) of a target pixel where the robot
      is not seen, seen gaps saturating at it (module docstring).
    - `seen_gap`: with `unseen_gap`, ``"saturated"`` or ``"clipped"`` (module docstring).
    - `inside_weight`, `obstacle_inside_weight`: optional; a pixel where the robot is seen
      inside a target, or an obstacle, costs this times the depth inside, times the term's
      weight (module docstring, "Inside terms").
    """

    name = "combined"
    Options = CombinedOptions

    def last_frames(self, image):
        return self.options.target_frames if image.role == "target" else None

    def unseen(self, image):
        return self.options.unseen_gap if image.role == "target" else None

    def seen_limit(self, image):
        return self.options.seen_gap

    def inside_weight(self, image):
        return (self.options.inside_weight if image.role == "target" else
                self.options.obstacle_inside_weight)

    def weights(self, images):
        targets = self._need(images, "target", self.name)
        obstacles = [n for n, im in images.items() if im.role == "obstacle"]
        alpha = self.options.alpha
        w = {n: alpha / len(targets) for n in targets}
        w.update({n: -(1.0 - alpha) / len(obstacles) for n in obstacles})
        return w
