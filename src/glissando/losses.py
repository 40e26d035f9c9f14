"""Training losses of Glissando-Net (paper eq. 6; docs/training.md).

``L = w_shape * L_shape + w_kld * L_kld + w_pose * L_per_point + w_scale * L_scale``

* ``L_shape``: EMD (default; :func:`glissando.ops.emd` with its fast method) or Chamfer
  (:func:`glissando.ops.chamfer_distance`: squared nearest-neighbour distances, mean per direction,
  summed) between the predicted and the ground-truth canonical clouds (NOCS frame, diagonal 1).
* ``L_kld``: KL divergence of ``N(mu, sigma^2)`` to ``N(0, I)``, **averaged** over the batch and
  the latent dimensions (so that the paper's weight of 100 does not grow with the latent size).
* ``L_per_point`` (metres): ``mean_x || (s_hat R_hat x + t_hat) - (s R x + t) ||_2`` over the
  ground-truth canonical points ``x``. For objects flagged ``symmetric`` (about canonical +y) the
  ground-truth rotation is first canonicalised (docs/conventions.md, "Symmetric rotations";
  :func:`glissando.geometry.canonicalize_symmetric_rotation`): the target of a symmetric object
  is the one rotation of its equivalence class with ``R02 = R20`` and ``R00 + R22 >= 0``, a
  function of the symmetry axis alone, so the pose head is never asked to guess an unobservable
  spin. We chose this over a symmetry-aware minimum because it gives a unique, smooth target (the
  minimum over sampled spins is quantised and its gradient switches between spins).
* ``L_scale``: ``|log s_hat - log s|``, for the scale head (ours; the paper has none).
* ``loss.rotation_loss: axes`` (ours) replaces the per-point rotation part by
  ``w_rotation * L_rotation`` (:func:`symmetry_aware_rotation_loss`): the mean distance between
  the predicted and true rotated canonical axes, only the symmetry axis +y for the rotations that
  the evaluation compares by that axis (:func:`glissando.categories.rotation_symmetric`: bottle,
  bowl, can, and mugs whose handle is hidden), so the loss ignores exactly what the metric
  ignores; the pose term is then the translation error alone.
* ``w_nocs * L_nocs`` (ours; :func:`nocs_map_loss`, with ``model.nocs_head``): the mean
  distance between the predicted and the true canonical point of every visible object pixel
  (NOCS units, the shape's diagonal = 1), under the same rule: where the evaluation compares by
  the symmetry axis, only what a spin about it keeps (the height along +y and the distance from
  the axis) is compared.

Every term is returned per sample ``(B,)`` and as the batch mean, so callers can log and weight
them separately. All terms are computed in float32, also under autocast (``precision:
bf16-mixed`` / ``16-mixed``): :func:`glissando_loss` turns autocast off for its body, because
autocast would otherwise run the matrix products of the pose term and of the Chamfer candidate
search in bfloat16 / float16 whatever the dtype of their inputs (about 3 significant digits).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch

from glissando.categories import rotation_symmetric_tensor
from glissando.geometry import canonicalize_symmetric_rotation
from glissando.ops import value_checks_enabled
from glissando.ops.emd._common import _METHODS as _EMD_METHODS

#: Shape-loss choices of ``LossConfig.shape``.
SHAPE_LOSSES = ("emd", "chamfer", "sinkhorn", "none")
#: ``LossConfig.pose_form``: "coupled" = the paper's per-point loss on the full predicted pose,
#: scale included (``s_hat R_hat x + t_hat`` against ``s R x + t``; the paper's has no scale);
#: "decoupled" = rotation and translation terms separated (see :func:`decoupled_pose_loss`).
POSE_FORMS = ("coupled", "decoupled")
#: ``LossConfig.emd_method`` values: those of :func:`glissando.ops.emd`.
EMD_METHODS = _EMD_METHODS
#: ``LossConfig.emd_cpu_path`` values (besides None), as in :func:`glissando.ops.emd`.
EMD_CPU_PATHS = ("numba", "numpy", "torch")
#: Symmetry handling choices of ``LossConfig.symmetry``.
SYMMETRY_MODES = ("canonicalize", "none")
#: ``LossConfig.rotation_loss``: "per_point" = the rotation inside the per-point pose term (the
#: paper); "axes" = its own term, :func:`symmetry_aware_rotation_loss` (needs the decoupled form).
ROTATION_LOSSES = ("per_point", "axes")


@dataclasses.dataclass
class LossConfig:
    """Weights and switches of :func:`glissando_loss` (the ``loss:`` section of a config)."""

    shape: str = "emd"
    emd_method: str = "auction"
    # The auction's implementation for CPU tensors (glissando.ops.emd's cpu_path): None = the
    # fastest CPU one; "torch" = the code GPU tensors run (tests, comparisons).
    emd_cpu_path: str | None = None
    w_shape: float = 1.0
    w_kld: float = 100.0
    w_pose: float = 100.0
    w_scale: float = 10.0
    # Auxiliary category cross-entropy (not in the paper; needs model.num_categories > 0).
    w_category: float = 0.0
    # pose_form="decoupled" only: factor on the rotation part of the pose term.
    rotation_weight: float = 1.0
    symmetry: str = "canonicalize"
    pose_form: str = "coupled"
    rotation_loss: str = "per_point"
    # rotation_loss="axes" only: weight of the rotation term (chord lengths of unit axes, ~rad).
    w_rotation: float = 1.0
    # Dense NOCS-map term (needs model.nocs_head and the dataset's NOCS maps).
    w_nocs: float = 0.0

    def __post_init__(self):
        if self.rotation_loss not in ROTATION_LOSSES:
            raise ValueError(
                f"loss.rotation_loss must be one of {ROTATION_LOSSES}, got {self.rotation_loss!r}"
            )
        if self.rotation_loss == "axes" and self.pose_form != "decoupled":
            raise ValueError(
                "loss.rotation_loss=axes needs loss.pose_form=decoupled (the coupled per-point "
                "term already contains the rotation)"
            )
        if self.pose_form not in POSE_FORMS:
            raise ValueError(f"loss.pose_form must be one of {POSE_FORMS}, got {self.pose_form!r}")
        if self.shape not in SHAPE_LOSSES:
            raise ValueError(f"loss.shape must be one of {SHAPE_LOSSES}, got {self.shape!r}")
        # Checked whatever loss.shape is: a config is often rerun with --set loss.shape=emd.
        if self.emd_method not in EMD_METHODS:
            raise ValueError(
                f"loss.emd_method must be one of {EMD_METHODS}, got {self.emd_method!r}"
            )
        if self.emd_cpu_path not in (None, *EMD_CPU_PATHS):
            raise ValueError(
                f"loss.emd_cpu_path must be null or one of {EMD_CPU_PATHS}, got "
                f"{self.emd_cpu_path!r}"
            )
        if self.symmetry not in SYMMETRY_MODES:
            raise ValueError(
                f"loss.symmetry must be one of {SYMMETRY_MODES}, got {self.symmetry!r}"
            )
        for name in (
            "w_shape",
            "w_kld",
            "w_pose",
            "w_scale",
            "w_category",
            "rotation_weight",
            "w_rotation",
            "w_nocs",
        ):
            value = getattr(self, name)
            # Not a bool: true was taken as the weight 1.
            if (
                not isinstance(value, (int, float))
                or isinstance(value, bool)
                or not math.isfinite(value)
                or value < 0
            ):
                raise ValueError(f"loss.{name} must be a finite number >= 0, got {value!r}")


def target_rotation(R: torch.Tensor, symmetric: torch.Tensor | None, mode: str) -> torch.Tensor:
    """The rotation the pose head is trained towards: ``R (B,3,3)``, ``symmetric (B,)`` bool."""
    if mode == "none" or symmetric is None:
        return R
    symmetric = torch.as_tensor(symmetric, dtype=torch.bool, device=R.device)
    # No branch on symmetric.any(): that would be a host sync per step on a GPU, and the
    # canonical form of B rotations costs next to nothing.
    canonical = canonicalize_symmetric_rotation(R)
    return torch.where(symmetric[:, None, None], canonical, R)


def per_point_pose_loss(
    points: torch.Tensor,
    R_pred: torch.Tensor,
    t_pred: torch.Tensor,
    s_pred: torch.Tensor,
    R_gt: torch.Tensor,
    t_gt: torch.Tensor,
    s_gt: torch.Tensor,
) -> torch.Tensor:
    """Per-point L2 pose loss, metres: ``(B,)``.

    Args:
        points: ``(B, N, 3)`` ground-truth canonical points (NOCS frame).
        R_pred, R_gt: ``(B, 3, 3)`` rotations canonical -> camera.
        t_pred, t_gt: ``(B, 3)`` translations in metres.
        s_pred, s_gt: ``(B,)`` scales (metric bbox diagonal) in metres.

    Returns:
        ``mean_n || (s_pred R_pred x_n + t_pred) - (s_gt R_gt x_n + t_gt) ||_2`` per sample. The
        norm is not squared (as in the paper), so its gradient is bounded; a tiny epsilon inside the
        square root keeps the gradient finite where both clouds coincide.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    B = points.shape[0]
    for name, value, shape in (
        ("R_pred", R_pred, (B, 3, 3)),
        ("R_gt", R_gt, (B, 3, 3)),
        ("t_pred", t_pred, (B, 3)),
        ("t_gt", t_gt, (B, 3)),
        ("s_pred", s_pred, (B,)),
        ("s_gt", s_gt, (B,)),
    ):
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
    posed_pred = s_pred[:, None, None] * points @ R_pred.transpose(1, 2) + t_pred[:, None, :]
    posed_gt = s_gt[:, None, None] * points @ R_gt.transpose(1, 2) + t_gt[:, None, :]
    squared = (posed_pred - posed_gt).pow(2).sum(dim=-1)
    return torch.sqrt(squared + 1e-12).mean(dim=-1)


def per_point_pose_loss_naive(points, R_pred, t_pred, s_pred, R_gt, t_gt, s_gt) -> torch.Tensor:
    """Loop twin of :func:`per_point_pose_loss` (one point at a time), for tests."""
    losses = []
    for b in range(points.shape[0]):
        total = points.new_zeros(())
        for x in points[b]:
            a = s_pred[b] * (R_pred[b] @ x) + t_pred[b]
            c = s_gt[b] * (R_gt[b] @ x) + t_gt[b]
            total = total + torch.sqrt(((a - c) ** 2).sum() + 1e-12)
        losses.append(total / points.shape[1])
    return torch.stack(losses)


def decoupled_pose_loss(
    points, R_pred, t_pred, R_gt, t_gt, s_gt, rotation_weight: float = 1.0
) -> torch.Tensor:
    """Per-point loss with rotation and translation separated, metres: ``(B,)``.

    ``rotation_weight * mean_n || s (R_pred - R_gt) x_n || + || t_pred - t_gt ||`` (with the
    default ``rotation_weight = 1``: equal to
    :func:`per_point_pose_loss` when the translation and scale are right, but the rotation's
    gradient no longer vanishes while the translation is far off. (With the coupled form, a
    translation error larger than the object makes every point's error direction nearly the
    same, and since the canonical points are centred the rotation gradient averages to ~0; in a
    single crop the depth error from the unobservable metric size is such an error.) The scale is
    then supervised by the log-scale term alone. ``rotation_weight`` > 1 favours the rotation
    part: the translation part keeps an irreducible error (the metric size, hence the depth, is
    ambiguous in a crop) whose unit-norm gradient is noise for the shared features.
    """
    rotation = per_point_pose_loss(points, R_pred, t_gt, s_gt, R_gt, t_gt, s_gt)
    translation = torch.sqrt((t_pred - t_gt).pow(2).sum(dim=-1) + 1e-12)
    return rotation_weight * rotation + translation


def symmetry_aware_rotation_loss(
    R_pred: torch.Tensor, R_gt: torch.Tensor, axis_only: torch.Tensor
) -> torch.Tensor:
    """Distance between rotations as the evaluation sees them: ``(B,)``, chord lengths of unit
    vectors (``2 sin(angle / 2)``, ~radians for small errors).

    Args:
        R_pred, R_gt: ``(B, 3, 3)`` rotations canonical -> camera.
        axis_only: ``(B,)`` bool: compare the rotated symmetry axis (canonical +y, the second
            column) alone, as :func:`glissando.metrics.rotation_error_deg` does for the
            rotations :func:`glissando.categories.rotation_symmetric` names; otherwise the mean
            over the three rotated axes.

    The norms are not squared (bounded gradients, as the per-point term); a tiny epsilon inside
    the square root keeps the gradient finite where the rotations coincide.
    """
    B = R_pred.shape[0]
    for name, value in (("R_pred", R_pred), ("R_gt", R_gt)):
        if tuple(value.shape) != (B, 3, 3):
            raise ValueError(f"{name} must have shape ({B}, 3, 3), got {tuple(value.shape)}")
    if tuple(axis_only.shape) != (B,):
        raise ValueError(f"axis_only must have shape ({B},), got {tuple(axis_only.shape)}")
    chords = torch.sqrt((R_pred - R_gt).pow(2).sum(dim=-2) + 1e-12)  # (B, 3): per axis
    return torch.where(axis_only.to(torch.bool), chords[:, 1], chords.mean(dim=-1))


def axis_twist_loss(output: Any, R_gt: torch.Tensor, axis_only: torch.Tensor) -> torch.Tensor:
    """Rotation term of ``rotation_repr="axis_twist"``: ``(B,)``.

    ``||R_hat e_y - R e_y||`` (the symmetry axis, every object) plus, where the evaluation
    compares the whole rotation (not ``axis_only``), the spin's cross-entropy over the bins
    (nats) and the L1 error of the true bin's offset (bins). The spin target is read in the
    head's frame (``output.head_to_camera``, the viewing ray's rotation for allocentric heads),
    about the true axis (`glissando.model.heads.axis_twist_from_rotation`).

    With the axis classifier (``output.axis_logits``, ``model.axis_bins > 0``) the axis term is
    the cross-entropy towards the direction nearest the true axis (head frame) plus the mean
    chord between the true axis and the refined axes (`glissando.model.heads.refined_axes`) of
    every direction within one lattice spacing of it (`axis_bins_near`; the nearest always):
    overlapping bins, so that when the classifier picks a neighbour of the right direction (the
    axes of standing objects spread over several directions with the camera's elevation), that
    neighbour's residual still points at the axis.
    """
    from glissando.model.heads import (
        axis_bin_directions,
        axis_bins_near,
        axis_twist_from_rotation,
        nearest_axis_bin,
        refined_axes,
        twist_bin_targets,
    )

    R_pred = output.rotation.float()
    logits = output.twist_logits.float()
    offsets = output.twist_offsets.float()
    R_head = R_gt
    if output.head_to_camera is not None:
        R_head = output.head_to_camera.float().transpose(1, 2) @ R_gt
    axis_logits = getattr(output, "axis_logits", None)
    if axis_logits is None:
        axis_chord = torch.sqrt((R_pred[:, :, 1] - R_gt[:, :, 1]).pow(2).sum(dim=-1) + 1e-12)
    else:
        axis_logits = axis_logits.float()
        axis_gt = R_head[:, :, 1]
        bins = axis_logits.shape[1]
        target = nearest_axis_bin(axis_gt, bins)
        directions = axis_bin_directions(bins, axis_gt.device, axis_gt.dtype)
        refined = refined_axes(directions, output.axis_residuals.float())  # (B, M, 3)
        chords = torch.sqrt((refined - axis_gt[:, None]).pow(2).sum(dim=-1) + 1e-12)  # (B, M)
        near = axis_bins_near(axis_gt, bins).to(chords.dtype)
        axis_chord = (chords * near).sum(dim=1) / near.sum(dim=1)
        axis_chord = axis_chord + torch.nn.functional.cross_entropy(
            axis_logits, target, reduction="none"
        )
    _, phi = axis_twist_from_rotation(R_head)
    index, offset = twist_bin_targets(phi, logits.shape[1])
    spin = torch.nn.functional.cross_entropy(logits, index, reduction="none")
    spin = spin + (offsets.gather(1, index[:, None]).squeeze(1) - offset).abs()
    return axis_chord + torch.where(axis_only.to(torch.bool), torch.zeros_like(spin), spin)


def symmetry_aware_rotation_loss_naive(R_pred, R_gt, axis_only) -> torch.Tensor:
    """Loop twin of :func:`symmetry_aware_rotation_loss` (one sample and axis at a time)."""
    out = []
    for b in range(R_pred.shape[0]):
        axes = [1] if bool(axis_only[b]) else [0, 1, 2]
        chords = [torch.sqrt(((R_pred[b, :, i] - R_gt[b, :, i]) ** 2).sum() + 1e-12) for i in axes]
        out.append(torch.stack(chords).mean())
    return torch.stack(out)


def _nocs_pixel_distances(pred: torch.Tensor, target: torch.Tensor, axis_only) -> torch.Tensor:
    """``(B, H, W)`` distances between ``(B, 3, H, W)`` canonical maps; for ``axis_only``
    samples between ``(r, y)`` pairs, ``r = sqrt(x^2 + z^2)`` (invariant to a spin about +y)."""
    full = torch.sqrt((pred - target).pow(2).sum(dim=1) + 1e-12)
    radius_pred = torch.sqrt(pred[:, 0].pow(2) + pred[:, 2].pow(2) + 1e-12)
    radius_true = torch.sqrt(target[:, 0].pow(2) + target[:, 2].pow(2) + 1e-12)
    spin_free = torch.sqrt(
        (radius_pred - radius_true).pow(2) + (pred[:, 1] - target[:, 1]).pow(2) + 1e-12
    )
    return torch.where(axis_only.to(torch.bool)[:, None, None], spin_free, full)


def nocs_map_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, axis_only: torch.Tensor
) -> torch.Tensor:
    """Dense NOCS-map term: ``(B,)``, the mean over each crop's visible object pixels of the
    distance between predicted and true centred canonical points (NOCS units: the shape's
    bbox diagonal is 1); 0 for a crop without visible pixels.

    Args:
        pred: ``(B, 3, H, W)`` the network's map (`GlissandoOutput.nocs_map`).
        target: ``(B, 3, H, W)`` the dataset's ``nocs`` (``coord - 0.5``).
        mask: ``(B, H, W)`` the visible mask, 1 on the object (any value > 0.5 counts).
        axis_only: ``(B,)`` bool, the rotations the evaluation compares by the symmetry axis
            (:func:`glissando.categories.rotation_symmetric`): their coordinates are compared
            as ``(sqrt(x^2 + z^2), y)``, what every spin about canonical +y leaves unchanged,
            so the term asks nothing of the spin that the rotation term does not.

    Distances are not squared (bounded gradients, as the pose terms); a tiny epsilon inside the
    square roots keeps the gradient finite where they vanish.
    """
    if pred.dim() != 4 or pred.shape[1] != 3:
        raise ValueError(f"pred must have shape (B, 3, H, W), got {tuple(pred.shape)}")
    B, _, H, W = pred.shape
    if tuple(target.shape) != (B, 3, H, W):
        raise ValueError(f"target must have shape {(B, 3, H, W)}, got {tuple(target.shape)}")
    if tuple(mask.shape) != (B, H, W):
        raise ValueError(f"mask must have shape {(B, H, W)}, got {tuple(mask.shape)}")
    if tuple(axis_only.shape) != (B,):
        raise ValueError(f"axis_only must have shape ({B},), got {tuple(axis_only.shape)}")
    weights = (mask > 0.5).to(pred.dtype)
    distances = _nocs_pixel_distances(pred, target, axis_only)
    count = weights.sum(dim=(1, 2))
    return (distances * weights).sum(dim=(1, 2)) / count.clamp(min=1.0)


def nocs_map_loss_naive(pred, target, mask, axis_only) -> torch.Tensor:
    """Loop twin of :func:`nocs_map_loss` (one pixel at a time)."""
    out = []
    for b in range(pred.shape[0]):
        terms = []
        for i in range(pred.shape[2]):
            for j in range(pred.shape[3]):
                if mask[b, i, j] <= 0.5:
                    continue
                p, t = pred[b, :, i, j], target[b, :, i, j]
                if bool(axis_only[b]):
                    p = torch.stack([torch.sqrt(p[0] ** 2 + p[2] ** 2 + 1e-12), p[1]])
                    t = torch.stack([torch.sqrt(t[0] ** 2 + t[2] ** 2 + 1e-12), t[1]])
                terms.append(torch.sqrt(((p - t) ** 2).sum() + 1e-12))
        out.append(torch.stack(terms).mean() if terms else 0.0 * pred[b].sum())
    return torch.stack(out)


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)) averaged over latent dimensions: ``(B,)``.

    ``mu``, ``logvar``: ``(B, D)``. Per dimension ``0.5 (mu^2 + exp(logvar) - 1 - logvar)``.
    """
    if mu.shape != logvar.shape or mu.ndim != 2:
        raise ValueError(
            f"mu and logvar must both be (B, D), got {tuple(mu.shape)} and {tuple(logvar.shape)}"
        )
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).mean(dim=-1)


def log_scale_loss(s_pred: torch.Tensor, s_gt: torch.Tensor) -> torch.Tensor:
    """``|log s_pred - log s_gt|`` per sample, ``(B,)``; scales in metres, > 0."""
    return (torch.log(s_pred.clamp_min(1e-8)) - torch.log(s_gt.clamp_min(1e-8))).abs()


def category_loss(logits: torch.Tensor | None, category_id: torch.Tensor | None) -> torch.Tensor:
    """Mean cross-entropy of ``logits (B, C)`` against 1-based ``category_id (B,)`` (class =
    id - 1), in nats."""
    if logits is None:
        raise ValueError(
            "loss.w_category > 0 needs the model's category head: set model.num_categories to "
            "the number of categories (NOCS: 6)"
        )
    if category_id is None:
        raise ValueError("loss.w_category > 0 needs 'category_id' in the batch")
    target = torch.as_tensor(category_id, device=logits.device).long().reshape(-1) - 1
    if (
        target.numel()
        and value_checks_enabled(target)
        and (int(target.min()) < 0 or int(target.max()) >= logits.shape[1])
    ):
        raise ValueError(
            f"category_id must be in 1..{logits.shape[1]} (model.num_categories), got ids "
            f"{sorted(set((target + 1).tolist()))}"
        )
    return torch.nn.functional.cross_entropy(logits.float(), target)


def shape_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    kind: str,
    emd_method: str,
    emd_cpu_path: str | None = None,
) -> torch.Tensor:
    """Shape loss between canonical clouds ``pred (B,N,3)`` and ``gt (B,M,3)``: ``(B,)``.

    ``kind="emd"``: mean matched Euclidean distance (needs ``N == M``; ``emd_cpu_path``: the
    auction's CPU implementation, :func:`glissando.ops.emd`); ``"chamfer"``: squared NN
    distances, mean per direction, summed; ``"sinkhorn"``: geomloss's debiased Sinkhorn
    divergence with Euclidean cost (:func:`glissando.ops.sinkhorn_divergence`, default blur and
    scaling; input units like EMD; N and M may differ).
    """
    from glissando import ops

    if kind == "emd":
        if pred.shape[1] != gt.shape[1]:
            raise ValueError(
                f"EMD needs as many predicted as ground-truth points, got {pred.shape[1]} and "
                f"{gt.shape[1]}: set data.num_points to the model's num_points or use "
                "loss.shape=chamfer"
            )
        return ops.emd(pred, gt, method=emd_method, cpu_path=emd_cpu_path)
    if kind == "chamfer":
        return ops.chamfer_distance(pred, gt)
    if kind == "sinkhorn":
        return ops.sinkhorn_divergence(pred, gt)
    raise ValueError(f"unknown shape loss {kind!r}; expected one of {SHAPE_LOSSES}")


def _compared_by_axis(batch: dict[str, Any], symmetry: str, R_gt: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: the rotations the evaluation compares by their symmetry axis alone
    (:func:`glissando.categories.rotation_symmetric_tensor`, the rule of the metric, on the
    device); none with ``loss.symmetry=none``."""
    if symmetry == "none":
        return torch.zeros(R_gt.shape[0], dtype=torch.bool, device=R_gt.device)
    for key in ("symmetric", "category", "handle_visible"):
        if key not in batch:
            raise ValueError(f"loss.rotation_loss=axes needs {key!r} in the batch")
    # Collated batches hold them as tensors on the batch's device already.
    symmetric = torch.as_tensor(batch["symmetric"], device=R_gt.device)
    visible = torch.as_tensor(batch["handle_visible"], device=R_gt.device)
    return rotation_symmetric_tensor(symmetric, batch["category"], visible)


def glissando_loss(
    output: Any, batch: dict[str, Any], config: LossConfig
) -> dict[str, torch.Tensor]:
    """The weighted training loss and its terms for one batch.

    Args:
        output: a :class:`glissando.model.GlissandoOutput` (``points (B,N,3)``, ``rotation
            (B,3,3)``, ``translation (B,3)`` m, ``scale (B,)`` m, ``mu``/``logvar`` ``(B,D)`` or
            None, ``category_logits (B,C)`` or None).
        batch: a collated batch (docs/internals.md): ``points`` (canonical GT, optional when the
            shape loss is off and ``pose_points`` is given), ``R``, ``t``, ``s``, ``symmetric``;
            ``category_id`` (1-based) when the category term is on.
        config: weights and switches.

    Returns:
        dict of scalar tensors: ``loss`` (weighted total), ``shape``, ``kld``, ``pose`` (metres;
        the translation alone with ``rotation_loss="axes"``), ``scale`` (log units),
        ``category`` (cross-entropy, nats; 0 when off), ``rotation`` (chord lengths; 0 unless
        ``rotation_loss="axes"``), ``nocs`` (NOCS units; 0 unless ``w_nocs > 0``); each term
        is the batch mean, unweighted.
    """
    # Autocast off: its lower-precision op list (matmul, bmm, baddbmm, ...) would otherwise
    # compute the pose term's posed points and the Chamfer candidates in bf16 / fp16.
    with torch.autocast(output.points.device.type, enabled=False):
        return _glissando_loss_float32(output, batch, config)


def _glissando_loss_float32(
    output: Any, batch: dict[str, Any], config: LossConfig
) -> dict[str, torch.Tensor]:
    pred_points = output.points.float()
    R_pred = output.rotation.float()
    t_pred = output.translation.float()
    s_pred = output.scale.float()
    R_gt = batch["R"].float()
    t_gt = batch["t"].float()
    s_gt = batch["s"].float().reshape(-1)
    gt_points = batch.get("points")
    if gt_points is None:
        gt_points = batch.get("pose_points")
    if gt_points is None:
        raise ValueError("batch has no 'points' (canonical ground-truth cloud) for the pose loss")
    gt_points = gt_points.float()

    zero = pred_points.new_zeros(())
    terms: dict[str, torch.Tensor] = {}
    if config.shape != "none" and config.w_shape > 0:
        terms["shape"] = shape_loss(
            pred_points, gt_points, config.shape, config.emd_method, config.emd_cpu_path
        ).mean()
    else:
        terms["shape"] = zero
    if output.mu is not None and output.logvar is not None:
        terms["kld"] = kl_divergence(output.mu.float(), output.logvar.float()).mean()
    else:
        terms["kld"] = zero
    terms["rotation"] = zero
    # The metric's rule, read once for the rotation and the NOCS-map terms.
    axis_only = None
    if config.rotation_loss == "axes" or config.w_nocs > 0:
        axis_only = _compared_by_axis(batch, config.symmetry, R_gt)
    if config.rotation_loss == "axes":
        if getattr(output, "twist_logits", None) is not None:
            terms["rotation"] = axis_twist_loss(output, R_gt, axis_only).mean()
        else:
            terms["rotation"] = symmetry_aware_rotation_loss(R_pred, R_gt, axis_only).mean()
        terms["pose"] = torch.sqrt((t_pred - t_gt).pow(2).sum(dim=-1) + 1e-12).mean()
    elif getattr(output, "twist_logits", None) is not None:
        raise ValueError(
            "model.rotation_repr=axis_twist is trained by its own rotation term: set "
            "loss.rotation_loss=axes (and loss.pose_form=decoupled)"
        )
    elif config.pose_form == "decoupled":
        R_target = target_rotation(R_gt, batch.get("symmetric"), config.symmetry)
        terms["pose"] = decoupled_pose_loss(
            gt_points, R_pred, t_pred, R_target, t_gt, s_gt, config.rotation_weight
        ).mean()
    else:
        R_target = target_rotation(R_gt, batch.get("symmetric"), config.symmetry)
        terms["pose"] = per_point_pose_loss(
            gt_points, R_pred, t_pred, s_pred, R_target, t_gt, s_gt
        ).mean()
    terms["scale"] = log_scale_loss(s_pred, s_gt).mean()
    terms["category"] = zero
    if config.w_category > 0:
        terms["category"] = category_loss(output.category_logits, batch.get("category_id"))
    terms["nocs"] = zero
    if config.w_nocs > 0:
        nocs_map = getattr(output, "nocs_map", None)
        if nocs_map is None:
            raise ValueError("loss.w_nocs > 0 needs the model's NOCS head: set model.nocs_head")
        for key in ("nocs", "mask"):
            if key not in batch:
                raise ValueError(
                    f"loss.w_nocs > 0 needs {key!r} in the batch (a NOCS dataset's maps, "
                    "loaded for models with model.nocs_head)"
                )
        terms["nocs"] = nocs_map_loss(
            nocs_map.float(), batch["nocs"].float(), batch["mask"].float(), axis_only
        ).mean()
    total = (
        config.w_shape * terms["shape"]
        + config.w_kld * terms["kld"]
        + config.w_pose * terms["pose"]
        + config.w_scale * terms["scale"]
        + config.w_category * terms["category"]
        + config.w_rotation * terms["rotation"]
        + config.w_nocs * terms["nocs"]
    )
    return {"loss": total, **terms}
