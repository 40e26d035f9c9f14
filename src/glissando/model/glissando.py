"""`GlissandoNet`: the whole network (paper section 3, docs/model.md) and its output structure.

Data flow (``B`` crops of ``H x W``; ``c = unet_base_channels``):

1. image ``(B, 3, H, W)`` in [0, 1] -> ``(image - mean) / std`` (buffers of the model) -> U-Net ->
   bottleneck and Feature 1..4.
2. Training (points and pose given, `point_encoder` on): PointNet++ over the canonical cloud with
   the point hierarchy (from ``hierarchy`` or computed in torch), with RoI features from the
   decoder maps of matching stride at the projections of SA levels 1..5 (1..4 with
   ``encoder_transform_levels=4``; none with DisEn) -> ``mu, logvar``;
   ``z = mu + sigma * eps`` in training mode, ``z = mu`` in eval mode.
   Inference (no points), or Glissando-Net*: ``z = 0``, the encoder never runs.
3. Decoder side (unless DisDe): Feature j -> vector; point decoder FC layers -> ``N x 3`` points and
   the 4096-d decoder output.
4. Pose heads on the decoder output (``pose_head="decoder"``, default), on the pooled bottleneck
   (``"image"``), as one joint MLP (``"joint"``) or absent (``"none"``: identity rotation and the
   translation of the initial bias, placeholders); scale head (or ``default_scale``).
"""

from __future__ import annotations

import copy
import math
from typing import NamedTuple

import torch
from torch import nn

from glissando.model.config import GlissandoConfig
from glissando.model.decoder import PointDecoder
from glissando.model.heads import (
    NOCSHead,
    PoseHeads,
    ScaleHead,
    decode_axis_twist,
    decode_translation,
    normalize_quaternion,
    quaternion_product,
    rotation_from_6d,
    viewing_ray_quaternion,
)
from glissando.model.pointnet2 import PointCloudEncoder
from glissando.model.transform import (
    DECODER_LAYER_TO_FEATURE,
    ENCODER_LEVEL_TO_DECODER_GROUP,
    FeatureToVector,
    project_canonical_points,
    sample_features_at_points,
)
from glissando.model.unet import NormLayer, UNet, group_norm_factory, init_weights
from glissando.ops import value_checks_enabled
from glissando.ops.pooling import AdaptiveAvgPool2d


class GlissandoOutput(NamedTuple):
    """Predictions for ``B`` crops.

    - ``points (B, N, 3)``: canonical cloud (NOCS frame, ~[-0.5, 0.5]^3);
    - ``quaternion (B, 4)``: unit, ``xyzw``, ``w >= 0``; ``rotation (B, 3, 3)`` the same rotation;
    - ``translation (B, 3)``: object centre in the camera frame, metres;
    - ``scale (B,)``: bbox diagonal, metres; so ``x_cam = scale * rotation @ x_can + translation``;
    - ``mu, logvar (B, latent_dim)``: the VAE posterior when the encoder ran, else None;
    - ``category_logits (B, num_categories)``: the auxiliary category classifier's logits (class
      ``k`` is ``category_id = k + 1``) when `GlissandoConfig.num_categories` > 0, else None;
    - ``twist_logits, twist_offsets (B, twist_bins)``: the spin classifier of
      ``rotation_repr="axis_twist"`` (else None) and ``head_to_camera (B, 3, 3)``, the rotation
      from the head's frame to the camera's (the viewing ray's with ``rotation_frame=
      "allocentric"``, else None: the identity); the loss reads the spin's target through it;
    - ``axis_logits (B, axis_bins)``, ``axis_residuals (B, axis_bins, 3)``: the axis classifier
      of ``axis_bins > 0`` (head frame; `glissando.model.heads.axis_bin_directions`), else None;
    - ``nocs_map (B, 3, H, W)``: each crop pixel's predicted centred canonical point with
      `GlissandoConfig.nocs_head` (meaningful on the object's pixels only), else None.
    """

    points: torch.Tensor
    quaternion: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    scale: torch.Tensor
    mu: torch.Tensor | None
    logvar: torch.Tensor | None
    category_logits: torch.Tensor | None = None
    twist_logits: torch.Tensor | None = None
    twist_offsets: torch.Tensor | None = None
    head_to_camera: torch.Tensor | None = None
    axis_logits: torch.Tensor | None = None
    axis_residuals: torch.Tensor | None = None
    nocs_map: torch.Tensor | None = None


def predicted_category_ids(category_logits: torch.Tensor) -> torch.Tensor:
    """The category head's most likely class as a 1-based ``category_id``: ``(B,)`` int64."""
    return category_logits.argmax(dim=1) + 1


def network_on_meta(config: GlissandoConfig, source: str, hint: str = "") -> GlissandoNet:
    """``GlissandoNet(config)`` built on the meta device: its tensors' names, shapes and counts
    without their memory, so that a config asking for sizes no machine holds is refused before
    anything is allocated. Raises UserError naming ``source`` (``hint`` appended) where the sizes
    are past any tensor."""
    from glissando.errors import UserError

    try:
        with torch.device("meta"):
            return GlissandoNet(config)
    except (RuntimeError, OverflowError, ValueError, TypeError, MemoryError) as err:
        raise UserError(
            f"{source}: the model config asks for a network that cannot exist "
            f"({type(err).__name__}: {str(err)[:200]}){hint}"
        ) from err


class GlissandoNet(nn.Module):
    """Glissando-Net. ``norm_layer(channels) -> nn.Module`` overrides the GroupNorm default."""

    def __init__(self, config: GlissandoConfig, norm_layer: NormLayer | None = None):
        super().__init__()
        if not isinstance(config, GlissandoConfig):
            raise TypeError(f"GlissandoNet expects a GlissandoConfig, got {type(config).__name__}")
        self.config = config
        # The U-Net's normalisation may differ from the rest (config.image_norm); an explicit
        # norm_layer argument overrides both.
        image_norm_layer = norm_layer or (nn.BatchNorm2d if config.image_norm == "batch" else None)
        norm_layer = norm_layer or group_norm_factory(
            config.gn_max_groups, config.gn_min_group_channels
        )
        self.register_buffer(
            "image_mean", torch.tensor(config.image_mean, dtype=torch.float32).view(1, 3, 1, 1)
        )
        self.register_buffer(
            "image_std", torch.tensor(config.image_std, dtype=torch.float32).view(1, 3, 1, 1)
        )
        self.unet = UNet(config.unet_base_channels, image_norm_layer or norm_layer)
        self.category_head: nn.Linear | None = None
        if config.num_categories > 0:
            self.category_head = nn.Linear(self.unet.bottleneck_channels, config.num_categories)
        self.category_templates: nn.Parameter | None = None
        if config.category_templates:
            # (C, N, 3) canonical points; zero at first, so the initial output is the decoder's.
            self.category_templates = nn.Parameter(
                torch.zeros(config.num_categories, config.num_points, 3)
            )
        feature_channels = config.feature_channels()

        # Decoder-side transform: one module per Feature 1..4.
        self.decoder_transforms: nn.ModuleList | None = None
        decoder_extra = [0] * 4
        if config.decoder_transform:
            self.decoder_transforms = nn.ModuleList(
                FeatureToVector(
                    feature_channels[j],
                    config.transform_channels,
                    config.transform_pool,
                    config.transform_dims[j],
                    norm_layer,
                )
                for j in range(4)
            )
            for layer, j in DECODER_LAYER_TO_FEATURE.items():
                decoder_extra[layer - 1] = config.transform_dims[j]
        self.point_decoder = PointDecoder(
            config.latent_dim + (config.num_categories if config.category_to_decoder else 0),
            config.decoder_fc,
            decoder_extra,
            config.num_points,
            norm_layer,
        )

        self.point_encoder: PointCloudEncoder | None = None
        if config.point_encoder:
            extra = [0] * len(config.sa_npoints)
            if config.encoder_transform:
                levels = config.encoder_transform_levels
                extra[:levels] = config.encoder_level_channels()
            self.point_encoder = PointCloudEncoder(
                config.latent_dim, config.sa_mlps, config.sa_radii, extra, norm_layer
            )

        self.nocs_head: NOCSHead | None = None
        if config.nocs_head:
            # On Feature 4 (stride 1, c channels): one coordinate triple per input pixel.
            channels = config.unet_base_channels
            self.nocs_head = NOCSHead(
                channels, max(16, 2 * channels), image_norm_layer or norm_layer
            )
        if config.pose_head == "image":
            pose_channels = (
                self.unet.bottleneck_channels
                if config.image_pose_source == "bottleneck"
                else feature_channels[0]
            )
            if config.nocs_to_pose:
                pose_channels += 3
            pose_in = pose_channels * config.image_pose_pool**2
            self.image_pose_pool = AdaptiveAvgPool2d(config.image_pose_pool)
        else:
            pose_in = self.point_decoder.out_features
            self.image_pose_pool = None
        self.pose_heads: PoseHeads | None = None
        if config.pose_head != "none":
            self.pose_heads = PoseHeads(
                pose_in,
                config.pose_hidden,
                joint=config.pose_head == "joint",
                init_depth_ratio=config.init_depth_ratio,
                norm_layer=norm_layer,
                rotation_repr=config.rotation_repr,
                residual_translation=config.pose_prior,
                twist_bins=config.twist_bins,
                axis_bins=config.axis_bins,
            )
        self.scale_head: ScaleHead | None = None
        if config.scale_head:
            self.scale_head = ScaleHead(
                pose_in, config.scale_hidden, config.init_scale, norm_layer, config.pose_prior
            )
        if config.pose_prior:
            # Per category (class k = category_id k + 1): mean log scale (log metres) and mean
            # translation parameters (du, dv, log z S / f) of the training split; buffers, so
            # they travel in checkpoints and exports. Until `set_pose_prior` they hold the
            # initial biases of a model without the prior.
            count = config.num_categories
            self.register_buffer(
                "pose_prior_log_scale", torch.full((count,), math.log(config.init_scale))
            )
            self.register_buffer(
                "pose_prior_translation",
                torch.tensor([0.0, 0.0, math.log(config.init_depth_ratio)]).repeat(count, 1),
            )
        self.reset_parameters()

    def set_pose_prior(self, log_scale: torch.Tensor, translation: torch.Tensor) -> None:
        """Set the category means of `GlissandoConfig.pose_prior`: ``log_scale (C,)`` (log
        metres) and ``translation (C, 3)`` (``(du, dv, log z S / f)`` of
        `glissando.model.encode_translation`), class ``k`` = ``category_id k + 1``."""
        if not self.config.pose_prior:
            raise ValueError("set_pose_prior: this model has no pose prior (config.pose_prior)")
        count = self.config.num_categories
        log_scale = torch.as_tensor(log_scale, dtype=torch.float32)
        translation = torch.as_tensor(translation, dtype=torch.float32)
        if log_scale.shape != (count,) or translation.shape != (count, 3):
            raise ValueError(
                f"set_pose_prior: expected log_scale ({count},) and translation ({count}, 3), "
                f"got {tuple(log_scale.shape)} and {tuple(translation.shape)}"
            )
        if not (torch.isfinite(log_scale).all() and torch.isfinite(translation).all()):
            raise ValueError("set_pose_prior: the category means must be finite")
        with torch.no_grad():
            self.pose_prior_log_scale.copy_(log_scale)
            self.pose_prior_translation.copy_(translation)

    # ------------------------------------------------------------------------------------------
    def reset_parameters(self) -> None:
        """The documented initialisation (`glissando.model.unet.init_weights`, output layers)."""
        init_weights(self)
        self.point_decoder.reset_output_layer()
        if self.point_encoder is not None:
            self.point_encoder.reset_output_layers()
        if self.pose_heads is not None:
            self.pose_heads.reset_output_layers()
        if self.scale_head is not None:
            self.scale_head.reset_output_layers()
        if self.nocs_head is not None:
            self.nocs_head.reset_output_layers()
        if self.category_head is not None:
            # Near-uniform initial class probabilities (cross-entropy starts at log C).
            nn.init.normal_(self.category_head.weight, 0.0, 0.01)
            nn.init.zeros_(self.category_head.bias)
        if self.category_templates is not None:
            nn.init.zeros_(self.category_templates)

    # ------------------------------------------------------------------------------------------
    def _check_inputs(self, image: torch.Tensor, K_crop: torch.Tensor) -> None:
        h, w = self.config.image_size
        if image.dim() != 4 or image.shape[1] != 3 or tuple(image.shape[2:]) != (h, w):
            raise ValueError(
                f"GlissandoNet: image must be (B, 3, {h}, {w}) (config.image_size = (H, W)), "
                f"got {tuple(image.shape)}"
            )
        if not image.is_floating_point():
            raise ValueError(f"GlissandoNet: image must be float in [0, 1], got {image.dtype}")
        if K_crop.shape != (image.shape[0], 3, 3):
            raise ValueError(
                f"GlissandoNet: K_crop must be (B, 3, 3) = ({image.shape[0]}, 3, 3), "
                f"got {tuple(K_crop.shape)}"
            )

    def _category_one_hot(self, category_id, b: int, dtype) -> torch.Tensor:
        """``(B, C)`` one-hot of the given 1-based ``category_id (B,)`` (`category_input`)."""
        count = self.config.num_categories
        if category_id is None:
            raise ValueError(
                "GlissandoNet: this model takes the object's category (config.category_input): "
                "pass category_id (B,), 1-based"
            )
        if category_id.shape != (b,) or category_id.is_floating_point():
            raise ValueError(
                f"GlissandoNet: category_id must be an integer tensor of shape ({b},), got "
                f"{tuple(category_id.shape)} {category_id.dtype}"
            )
        # A value check (a host sync on a GPU): glissando.ops.value_checks_enabled decides.
        if value_checks_enabled(category_id):
            if bool(((category_id < 1) | (category_id > count)).any()):
                raise ValueError(
                    f"GlissandoNet: category_id must be in 1..{count} (1-based), got "
                    f"{category_id.tolist()}"
                )
        classes = torch.arange(1, count + 1, device=category_id.device)
        return (category_id[:, None] == classes).to(dtype)

    def _check_training_inputs(self, b, points, rotation, translation, scale) -> None:
        if points.dim() != 3 or points.shape[0] != b or points.shape[2] != 3:
            raise ValueError(f"GlissandoNet: points must be (B, N, 3), got {tuple(points.shape)}")
        if self.config.encoder_transform:
            missing = [
                name
                for name, v in (
                    ("rotation", rotation),
                    ("translation", translation),
                    ("scale", scale),
                )
                if v is None
            ]
            if missing:
                raise ValueError(
                    f"GlissandoNet: with points, the encoder-side transform needs the "
                    f"ground-truth pose; missing {missing}"
                )
            if rotation.shape != (b, 3, 3):
                raise ValueError(
                    f"GlissandoNet: rotation must be (B, 3, 3), got {tuple(rotation.shape)}"
                )
            if translation.shape != (b, 3):
                raise ValueError(
                    f"GlissandoNet: translation must be (B, 3) metres, "
                    f"got {tuple(translation.shape)}"
                )
            if scale.shape != (b,):
                raise ValueError(
                    f"GlissandoNet: scale must be (B,) metres, got {tuple(scale.shape)}"
                )

    def _hierarchy(self, points: torch.Tensor, hierarchy: dict | None) -> dict:
        spec = self.config.hierarchy_spec()
        if hierarchy is None:
            from glissando.ops import build_point_hierarchy

            with torch.no_grad():
                hierarchy = build_point_hierarchy(points.detach(), **spec)
        levels = len(spec["npoints"])
        if not isinstance(hierarchy, dict) or any(
            not isinstance(hierarchy.get(key), list | tuple) or len(hierarchy[key]) != levels
            for key in ("fps", "group")
        ):
            raise ValueError(
                f"GlissandoNet: hierarchy must be a dict with lists 'fps' and 'group' of "
                f"{levels} levels each (glissando.ops.build_point_hierarchy format)"
            )
        out = {"fps": [], "group": []}
        b = points.shape[0]
        previous = points.shape[1]
        for i, (n, k) in enumerate(zip(spec["npoints"], spec["nsamples"])):
            fps = torch.as_tensor(hierarchy["fps"][i], device=points.device).long()
            group = torch.as_tensor(hierarchy["group"][i], device=points.device).long()
            if fps.shape != (b, n) or group.shape != (b, n, k):
                raise ValueError(
                    f"GlissandoNet: hierarchy level {i} must have fps (B, {n}) and group "
                    f"(B, {n}, {k}) for B = {b} (config.hierarchy_spec()), got "
                    f"{tuple(fps.shape)} and {tuple(group.shape)}"
                )
            # Index ranges are value checks (4 host syncs per level on a GPU): they run where
            # glissando.ops.value_checks_enabled says (CPU tensors by default; the loaders
            # build the hierarchy with build_point_hierarchy, in range by construction).
            for name, index in (("fps", fps), ("group", group)):
                if index.numel() and value_checks_enabled(index):
                    if int(index.min()) < 0 or int(index.max()) >= previous:
                        raise ValueError(
                            f"GlissandoNet: hierarchy {name}[{i}] indexes outside 0..{previous - 1}"
                        )
            out["fps"].append(fps)
            out["group"].append(group)
            previous = n
        return out

    def encoder_side_features(
        self,
        decoder_outputs: tuple[torch.Tensor, ...],
        level: int,
        centres: torch.Tensor,
        rotation: torch.Tensor,
        translation: torch.Tensor,
        scale: torch.Tensor,
        K_crop: torch.Tensor,
    ) -> torch.Tensor:
        """RoI features ``(B, n, C)`` of the decoder map paired with SA ``level`` (0-based;
        ``decoder_outputs`` as `UNetOutput.decoder_outputs`) at the projections of canonical
        ``centres (B, n, 3)`` under the ground-truth pose."""
        group = ENCODER_LEVEL_TO_DECODER_GROUP[level]
        uv = project_canonical_points(centres, rotation, translation, scale, K_crop)
        return sample_features_at_points(
            decoder_outputs[group],
            uv,
            image_width=self.config.image_size[1],
            box_size=self.config.roi_box_sizes()[level],
            sampling_ratio=self.config.roi_sampling_ratio,
        )

    # ------------------------------------------------------------------------------------------
    def forward(
        self,
        image: torch.Tensor,
        K_crop: torch.Tensor,
        points: torch.Tensor | None = None,
        rotation: torch.Tensor | None = None,
        translation: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
        hierarchy: dict | None = None,
        category_id: torch.Tensor | None = None,
    ) -> GlissandoOutput:
        """``image (B, 3, H, W)`` float in [0, 1], ``K_crop (B, 3, 3)`` (crop pixels); training
        adds canonical ``points (B, N_gt, 3)`` and the pose ``rotation (B, 3, 3)``,
        ``translation (B, 3)`` m, ``scale (B,)`` m, and optionally ``hierarchy`` (the format of
        `glissando.ops.build_point_hierarchy` with `GlissandoConfig.hierarchy_spec`).

        Without points (or with `point_encoder` off) ``z = 0`` and the encoder never runs; the
        pose inputs are then ignored. ``category_id (B,)`` integer, 1-based (``k + 1`` for the
        config's ``k``-th category), is required with `category_input` and ignored otherwise."""
        self._check_inputs(image, K_crop)
        cfg = self.config
        b = image.shape[0]
        K_crop = K_crop.to(image.dtype)
        unet = self.unet((image - self.image_mean) / self.image_std)

        mu = logvar = None
        # getattr: the encoder may have been deleted (`del model.point_encoder`) after training.
        encoder = getattr(self, "point_encoder", None)
        if points is not None and encoder is not None:
            self._check_training_inputs(b, points, rotation, translation, scale)
            levels = self._hierarchy(points, hierarchy)
            extra_features = None
            if cfg.encoder_transform:
                pose = (
                    rotation.to(image.dtype),
                    translation.to(image.dtype),
                    scale.to(image.dtype),
                )

                def extra_features(level: int, centres: torch.Tensor) -> torch.Tensor:
                    return self.encoder_side_features(
                        unet.decoder_outputs, level, centres, *pose, K_crop
                    )

            mu, logvar = encoder(points.to(image.dtype), levels, extra_features)
            if self.training:
                z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
            else:
                z = mu
        else:
            z = image.new_zeros(b, cfg.latent_dim)

        category_logits = category_weights = None
        if self.category_head is not None:
            category_logits = self.category_head(unet.bottleneck.mean(dim=(2, 3)))
            if cfg.category_input:
                category_weights = self._category_one_hot(category_id, b, image.dtype)
            else:
                category_weights = torch.softmax(category_logits, dim=1)
            if cfg.category_to_decoder:
                z = torch.cat([z, category_weights], dim=1)

        extras: list[torch.Tensor | None] = [None] * 4
        if self.decoder_transforms is not None:
            for layer, j in DECODER_LAYER_TO_FEATURE.items():
                extras[layer - 1] = self.decoder_transforms[j](unet.features[j])
        points_pred, hidden = self.point_decoder(z, extras)
        if self.category_templates is not None:
            # The class-probability (or given one-hot) mix of the templates: (B, C) @ (C, N * 3).
            mix = category_weights @ self.category_templates.flatten(1)
            points_pred = points_pred + mix.view_as(points_pred)

        nocs_map = None
        if self.nocs_head is not None:
            nocs_map = self.nocs_head(unet.features[3])
        if self.image_pose_pool is not None:
            source = unet.bottleneck if cfg.image_pose_source == "bottleneck" else unet.features[0]
            pooled = self.image_pose_pool(source)
            if cfg.nocs_to_pose:
                pooled = torch.cat([pooled, self.image_pose_pool(nocs_map)], dim=1)
            pose_features = torch.flatten(pooled, 1)
        else:
            pose_features = hidden
        from glissando.geometry import matrix_to_quaternion, quaternion_to_matrix

        if self.pose_heads is not None:
            raw_rotation, t_params = self.pose_heads(pose_features)
        else:
            # Placeholders (no pose is predicted): identity rotation, crop centre at the initial
            # depth ratio, so downstream code sees finite values.
            raw_rotation = image.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(b, 4)
            t_params = image.new_tensor([0.0, 0.0, math.log(cfg.init_depth_ratio)])
            t_params = t_params.expand(b, 3)
        twist_logits = twist_offsets = head_to_camera = axis_logits = axis_residuals = None
        if self.pose_heads is None or cfg.rotation_repr == "quaternion":
            quaternion = normalize_quaternion(raw_rotation)
            rotation_pred = quaternion_to_matrix(quaternion)
        else:
            if cfg.rotation_repr == "6d":
                rotation_pred = rotation_from_6d(raw_rotation)
            else:
                decoded = decode_axis_twist(raw_rotation, cfg.twist_bins, cfg.axis_bins)
                rotation_pred, twist_logits, twist_offsets = decoded[:3]
                axis_logits, axis_residuals = decoded.axis_logits, decoded.axis_residuals
            quaternion = matrix_to_quaternion(rotation_pred)
        if cfg.rotation_frame == "allocentric":
            # Head rotation is relative to the crop centre's viewing ray: R_camera = R_ray R.
            ray = viewing_ray_quaternion(K_crop, cfg.image_size)
            head_to_camera = quaternion_to_matrix(ray)
            quaternion = normalize_quaternion(quaternion_product(ray, quaternion))
            rotation_pred = head_to_camera @ rotation_pred
        log_scale = None
        if self.scale_head is not None:
            log_scale = self.scale_head(pose_features)
        if cfg.pose_prior and self.pose_heads is not None:
            # Residuals from the category's means, mixed by the given one-hot category or the
            # category head's probabilities.
            t_params = t_params + category_weights @ self.pose_prior_translation.to(image.dtype)
            if log_scale is not None:
                log_scale = log_scale + category_weights @ self.pose_prior_log_scale.to(image.dtype)
        translation_pred = decode_translation(t_params, K_crop, cfg.image_size)
        if log_scale is not None:
            scale_pred = torch.exp(log_scale)
        else:
            scale_pred = image.new_full((b,), cfg.default_scale)
        return GlissandoOutput(
            points=points_pred,
            quaternion=quaternion,
            rotation=rotation_pred,
            translation=translation_pred,
            scale=scale_pred,
            mu=mu,
            logvar=logvar,
            category_logits=category_logits,
            twist_logits=twist_logits,
            twist_offsets=twist_offsets,
            head_to_camera=head_to_camera,
            axis_logits=axis_logits,
            axis_residuals=axis_residuals,
            nocs_map=nocs_map,
        )

    # ------------------------------------------------------------------------------------------
    def without_encoder(self) -> GlissandoNet:
        """A deep copy with the point encoder deleted (inference needs none of it)."""
        model = copy.deepcopy(self)
        model.point_encoder = None
        return model


def parameter_breakdown(model: nn.Module, depth: int = 2) -> dict[str, int]:
    """Trainable parameter counts per submodule, ``depth`` levels deep (dotted names), in module
    order, plus ``"total"``. Works on meta-device models (counts only shapes)."""
    counts: dict[str, int] = {}

    def visit(module: nn.Module, prefix: str, level: int) -> None:
        for name, child in module.named_children():
            full = f"{prefix}{name}"
            n = sum(p.numel() for p in child.parameters())
            if n == 0:
                continue
            counts[full] = n
            if level < depth:
                visit(child, full + ".", level + 1)

    visit(model, "", 1)
    counts["total"] = sum(p.numel() for p in model.parameters())
    return counts


def format_parameter_breakdown(breakdown: dict[str, int]) -> str:
    """A Markdown table of `parameter_breakdown` (millions, with share of the total)."""
    total = breakdown["total"]
    lines = ["| module | parameters | share |", "|---|---:|---:|"]
    for name, n in breakdown.items():
        indent = "&nbsp;&nbsp;" * name.count(".")
        label = "**total**" if name == "total" else f"{indent}`{name}`"
        lines.append(f"| {label} | {n:,} | {100.0 * n / total:.1f}% |")
    return "\n".join(lines)
