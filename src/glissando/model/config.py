"""`GlissandoConfig`: every architectural choice of Glissando-Net, one JSON-serialisable dataclass.

Presets:

- `GlissandoConfig.paper()`: the paper's network (128x128 crops, 2048 points, latent 256, five U-Net
  groups, five set-abstraction layers, FC decoder 256-512-1024-2048-4096, two 5-layer pose MLPs),
  about 67 million parameters (see docs/model.md for the per-module breakdown).
- `GlissandoConfig.pix3d()`: the paper's Pix3D variant (256x192 crops as (H, W) = (192, 256),
  10,000 points).
- `GlissandoConfig.demo()`: narrow channels, 64x64 crops, 512 points, for training on a 2-core CPU.
- `GlissandoConfig.tiny()`: a few hundred thousand parameters, for unit tests.

Ablation switches (docs/model.md has the full list): `latent_dim`, `pose_head`
(``"decoder"`` | ``"image"`` | ``"none"`` | ``"joint"``), `encoder_transform` (False = DisEn),
`encoder_transform_levels`, `roi_box_size` and `roi_sampling_ratio` (the RoI neighbourhood;
``legacy_roi()`` is the single-sample, four-level transform of earlier versions),
`decoder_transform` (False = DisDe), `point_encoder` (False = Glissando-Net*), `scale_head`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

from glissando.errors import UserError

POSE_HEAD_MODES = ("decoder", "image", "none", "joint")
#: ``rotation_repr``: the rotation head's output (glissando.model.heads).
ROTATION_REPRS = ("quaternion", "6d", "axis_twist")
#: ``rotation_frame``: what the rotation head's rotation is relative to (glissando.model.heads).
ROTATION_FRAMES = ("camera", "allocentric")
#: ``image_pose_source``: the U-Net map of ``pose_head="image"``.
IMAGE_POSE_SOURCES = ("bottleneck", "feature1")
IMAGE_NORMS = ("group", "batch")
#: Largest ``num_points``: 10x the largest preset (Pix3D, 10,000). The decoder's output layer
#: holds decoder_fc[-1] x 3N weights, 4.9 GB at the paper's widths for 100,000 points (x4 with
#: the gradients and Adam's two moments), so this is about the most one GPU trains; 2e9 points
#: (a typo, or the fuzz sweep) would be a multi-terabyte allocation minutes into a run, and the
#: value is refused when the config is built instead, from a YAML, --set or a weights file.
MAX_NUM_POINTS = 100_000

# Number of U-Net encoder (and decoder) groups. Fixed by the architecture: the feature transforms
# take Feature 1-4 from decoder groups 2-5 and pair them with SA levels 1-4.
UNET_GROUPS = 5
NUM_FEATURES = 4
#: ``encoder_transform_levels`` values (see the field).
ENCODER_TRANSFORM_LEVELS = (4, 5)
#: Fields added after configs were first saved, with the value that a saved dict without the
#: key meant (`GlissandoConfig.from_dict`): checkpoints and weights keep their architecture.
ADDED_FIELDS = {"encoder_transform_levels": 4}
#: Defaults that changed when a field of `ADDED_FIELDS` was added: a dict without that field was
#: written before it, so its other missing keys take the defaults of then as well (one era per
#: dict, never old defaults for some missing fields and new ones for others).
FORMER_DEFAULTS = {"encoder_transform_levels": {"roi_box_size": None, "roi_sampling_ratio": 1}}


def _tuple(value: Any) -> Any:
    """Lists (from JSON) to tuples, recursively, so configs compare equal after a round trip."""
    if isinstance(value, list | tuple):
        return tuple(_tuple(v) for v in value)
    return value


@dataclass(frozen=True)
class GlissandoConfig:
    """Glissando-Net architecture. Lengths and units are given per field; see docs/model.md.

    Images are (3, H, W) float32 in [0, 1] with ``(H, W) = image_size``; both must be divisible by
    32 (five stride-2 groups). Points are canonical (NOCS frame, in [-0.5, 0.5]^3).
    """

    # --- input / output --------------------------------------------------------------------------
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the crop, pixels
    num_points: int = 2048  # N, points of the predicted canonical cloud
    image_mean: tuple[float, float, float] = (
        0.485,
        0.456,
        0.406,
    )  # per-channel, applied in forward
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    # The input convention: True = pixels outside the object's mask are black (0), as in the
    # paper ("input images with foreground objects masked"). The model does not mask; the loaders
    # (data.mask_background) and the Predictor (given masks) read this field so that training,
    # evaluation and prediction see the same kind of crop.
    input_masked: bool = False

    # --- RGB U-Net ------------------------------------------------------------------------------
    # Stem width; encoder group i (1..5) has unet_base_channels * 2**i output channels.
    unet_base_channels: int = 16
    # Normalisation in the U-Net: "group" (the default everywhere, batch-size independent) or
    # "batch" (BatchNorm2d: measured to learn the category faster from scratch at batch 32 on
    # the demo data; docs/model.md). Under DDP set trainer.sync_batchnorm for global statistics.
    image_norm: str = "group"
    # Auxiliary category classifier (not in the paper): a linear layer on the globally pooled
    # U-Net bottleneck giving ``num_categories`` logits (class = category_id - 1); 0 = none.
    # Trained with loss.w_category; it gives the image encoder a direct category signal.
    num_categories: int = 0
    # With the category head: the head's class probabilities join z at the point decoder's
    # input (its first FC layer otherwise sees only z, which is 0 at inference).
    category_to_decoder: bool = False
    # With the category head: one learned point template (N x 3, canonical units, zero at
    # initialisation) per category, mixed by the head's class probabilities and added to the
    # decoder's output points, so the decoder only has to predict the instance's deviation from
    # its category's shape (a shape prior in the manner of SPD, not in the paper).
    category_templates: bool = False
    # The object's category is an input (as from a detector; `forward(..., category_id=...)`):
    # its one-hot replaces the head's probabilities wherever they are used (decoder input,
    # templates). The head, if trained, is still an auxiliary signal and is still scored.
    # The paper's network takes no category ("a shared latent space across all categories").
    category_input: bool = False

    # --- point-cloud VAE encoder (PointNet++, training only) -----------------------------------
    latent_dim: int = 256
    point_encoder: bool = True  # False: Glissando-Net* (z = 0 always, no encoder parameters)
    sa_npoints: tuple[int, ...] = (1024, 512, 256, 64, 16)  # centres per SA level (FPS)
    sa_radii: tuple[float, ...] = (0.05, 0.1, 0.2, 0.35, 0.6)  # ball radii, canonical units
    sa_nsamples: tuple[int, ...] = (32, 32, 32, 32, 16)  # neighbours per centre
    sa_mlps: tuple[tuple[int, ...], ...] = (
        (32, 32, 64),
        (64, 64, 128),
        (128, 128, 256),
        (256, 256, 512),
        (512, 512, 1024),
    )  # shared-MLP widths per SA level

    # --- feature transform module ----------------------------------------------------------------
    encoder_transform: bool = True  # False: DisEn (no RoI features into the SA levels)
    decoder_transform: bool = True  # False: DisDe (no Feature 1-4 vectors into the FC decoder)
    # SA levels (finest first) that get RoI features from the image decoder: 5 = all five, SA
    # level i from the decoder group of the same scale (strides 1, 2, 4, 8, 16; the paper's text:
    # "both ... have five scales"); 4 = levels 1-4 from Feature 4..1 only (the paper's figure,
    # "Features 1-4", and this project's behaviour before the field existed).
    encoder_transform_levels: int = 5
    # RoI box side per SA level 1..encoder_transform_levels (finest first), in crop pixels;
    # None = one feature cell at each level (the feature stride). Paper preset: two feature cells
    # with sampling ratio 2, i.e. Mask R-CNN's 2 x 2 bilinear samples at +-1/2 cell around the
    # point: a tent-weighted average over the point's 3 x 3 cell neighbourhood (docs/model.md).
    roi_box_size: tuple[float, ...] | None = (2.0, 4.0, 8.0, 16.0, 32.0)
    roi_sampling_ratio: int = 2  # bilinear samples per box side (1 = the box centre only)
    transform_channels: int = 64  # conv output channels of each decoder-side transform
    transform_pool: int = 4  # adaptive average pool to (p, p) before the FC layer
    transform_dims: tuple[int, ...] = (768, 768, 768, 768)  # vector length from Feature 1..4

    # --- point decoder ---------------------------------------------------------------------------
    decoder_fc: tuple[int, ...] = (256, 512, 1024, 2048, 4096)

    # --- pose / scale heads ----------------------------------------------------------------------
    pose_head: str = "decoder"  # "decoder" | "image" | "none" | "joint"
    pose_hidden: tuple[int, ...] = (1024, 512, 256, 128)  # 4 hidden + 1 output = 5 FC layers
    image_pose_pool: int = 4  # pose_head="image": bottleneck pooled to (p, p) and flattened
    # pose_head="image": the map the pose and scale heads read, "bottleneck" (stride 32, the
    # paper's ablation) or "feature1" (Feature 1: the U-Net decoder's stride-8 map, 8c
    # channels), whose finer layout keeps where the parts that show the orientation are.
    image_pose_source: str = "bottleneck"
    scale_head: bool = True  # False: scale = default_scale (metres) for every input
    scale_hidden: tuple[int, ...] = (256, 64)
    default_scale: float = 0.2  # metres; the scale when scale_head is False
    # Beyond the paper (docs/model.md, "Pose options"). The rotation head's output: "quaternion"
    # (the paper's 4 values) or "6d" (two matrix columns, Gram-Schmidt; Zhou et al. 2019).
    # "axis_twist": the symmetry axis (3 values) and the spin about it as twist_bins classes
    # with an offset each (glissando.model.heads; trained with loss.rotation_loss=axes).
    rotation_repr: str = "quaternion"
    twist_bins: int = 12
    # rotation_repr="axis_twist": 0 regresses the axis as a unit vector; M > 0 classifies it
    # over M directions spread on the sphere, each with a residual (glissando.model.heads), so
    # that a rare axis (lying bottles and cans) is a class of its own.
    axis_bins: int = 0
    # "camera": the head predicts the camera-frame rotation (the paper); "allocentric": the
    # rotation relative to the viewing ray through the crop centre, which is what a crop shows;
    # the network converts it to the camera frame itself, so every output is camera-frame.
    rotation_frame: str = "camera"
    # Size and depth as residuals from the category's training-set means (model buffers
    # `pose_prior_log_scale`, `pose_prior_translation`, set by the trainer from the training
    # split), with zero-initialised output layers: the untrained network predicts the
    # category-mean size and crop translation. Needs the category (num_categories > 0): the
    # given one with category_input, else the category head's probabilities mix the means.
    pose_prior: bool = False
    # Beyond the paper: a dense head on Feature 4 (full resolution) that predicts every pixel's
    # centred canonical coordinates (the NOCS map of NOCS and DMSR), trained on the crops of the
    # dataset's `_coord.png` maps by loss.w_nocs: a target at every object pixel, where the
    # rotation alone is one target per crop. nocs_to_pose: the pose and scale heads also read
    # the predicted map, pooled like their features (needs pose_head="image").
    nocs_head: bool = False
    nocs_to_pose: bool = False
    # Initial biases so training starts sane: object diagonal (m) and the crop-invariant depth
    # z * S / f (metres), roughly the metric width of the crop at the object: ~object size *
    # crop margin (0.25 m: a 0.2 m object in a crop 1.25x its size; NOCS camera: depth ~0.6 m).
    init_scale: float = 0.2
    init_depth_ratio: float = 0.25

    # --- normalisation ---------------------------------------------------------------------------
    gn_max_groups: int = 32  # GroupNorm groups = largest divisor of C <= min(this, C // min_ch)
    gn_min_group_channels: int = 4

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", _as_hw(self.image_size))
        for name in (
            "image_mean",
            "image_std",
            "sa_npoints",
            "sa_radii",
            "sa_nsamples",
            "sa_mlps",
            "roi_box_size",
            "transform_dims",
            "decoder_fc",
            "pose_hidden",
            "scale_hidden",
        ):
            object.__setattr__(self, name, _tuple(getattr(self, name)))
        self.validate()

    # ------------------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise `UserError` naming the field when the configuration is inconsistent."""
        h, w = self.image_size
        if h <= 0 or w <= 0 or h % 32 or w % 32:
            raise UserError(
                f"GlissandoConfig.image_size must be positive multiples of 32 (five stride-2 "
                f"groups), got (H, W) = {self.image_size}"
            )
        _check_positive("num_points", self.num_points)
        if self.num_points > MAX_NUM_POINTS:
            raise UserError(
                f"GlissandoConfig.num_points must be at most {MAX_NUM_POINTS:,} points, got "
                f"{self.num_points:,}"
            )
        _check_positive("latent_dim", self.latent_dim)
        _check_positive("unet_base_channels", self.unet_base_channels)
        if self.image_norm not in IMAGE_NORMS:
            raise UserError(
                f"GlissandoConfig.image_norm must be one of {IMAGE_NORMS}, got {self.image_norm!r}"
            )
        if (
            not isinstance(self.num_categories, int)
            or isinstance(self.num_categories, bool)
            or self.num_categories < 0
        ):
            raise UserError(
                "GlissandoConfig.num_categories must be an int >= 0 (0 = no category head), "
                f"got {self.num_categories!r}"
            )
        for name in ("category_to_decoder", "category_templates", "category_input"):
            if getattr(self, name) and self.num_categories == 0:
                raise UserError(
                    f"GlissandoConfig.{name} needs the category head: set num_categories"
                )
        if len(self.image_mean) != 3 or len(self.image_std) != 3:
            raise UserError("GlissandoConfig.image_mean and image_std must have 3 values (RGB)")
        if any(s <= 0 for s in self.image_std):
            raise UserError(f"GlissandoConfig.image_std must be positive, got {self.image_std}")
        levels = len(self.sa_npoints)
        if levels != UNET_GROUPS:
            raise UserError(
                f"GlissandoConfig.sa_npoints must have {UNET_GROUPS} levels, got {levels}"
            )
        for name in ("sa_radii", "sa_nsamples", "sa_mlps"):
            if len(getattr(self, name)) != levels:
                raise UserError(
                    f"GlissandoConfig.{name} must have one entry per SA level ({levels}), "
                    f"got {len(getattr(self, name))}"
                )
        previous = self.num_points
        for i, n in enumerate(self.sa_npoints):
            if not 0 < n <= previous:
                raise UserError(
                    f"GlissandoConfig.sa_npoints[{i}] = {n} must be in 1..{previous} "
                    f"(the points of the level below; level 0 is num_points)"
                )
            previous = n
        if any(r <= 0 for r in self.sa_radii):
            raise UserError(f"GlissandoConfig.sa_radii must be positive, got {self.sa_radii}")
        if any(k <= 0 for k in self.sa_nsamples):
            raise UserError(f"GlissandoConfig.sa_nsamples must be positive, got {self.sa_nsamples}")
        if any(len(m) == 0 or any(c <= 0 for c in m) for m in self.sa_mlps):
            raise UserError("GlissandoConfig.sa_mlps entries must be non-empty positive widths")
        if (
            not isinstance(self.encoder_transform_levels, int)
            or isinstance(self.encoder_transform_levels, bool)
            or self.encoder_transform_levels not in ENCODER_TRANSFORM_LEVELS
        ):
            raise UserError(
                "GlissandoConfig.encoder_transform_levels must be 4 (SA levels 1-4, Features "
                f"4..1) or 5 (every SA level), got {self.encoder_transform_levels!r}"
            )
        if self.roi_box_size is not None and (
            len(self.roi_box_size) != self.encoder_transform_levels
            or any(b < 0 for b in self.roi_box_size)
        ):
            raise UserError(
                f"GlissandoConfig.roi_box_size must be None or {self.encoder_transform_levels} "
                "non-negative sizes in crop pixels, one per SA level with RoI features "
                f"(encoder_transform_levels), finest first; got {self.roi_box_size}"
            )
        _check_positive("roi_sampling_ratio", self.roi_sampling_ratio)
        _check_positive("transform_channels", self.transform_channels)
        _check_positive("transform_pool", self.transform_pool)
        if len(self.transform_dims) != NUM_FEATURES or any(d <= 0 for d in self.transform_dims):
            raise UserError(
                f"GlissandoConfig.transform_dims must be {NUM_FEATURES} positive lengths, "
                f"got {self.transform_dims}"
            )
        if len(self.decoder_fc) != NUM_FEATURES + 1 or any(d <= 0 for d in self.decoder_fc):
            raise UserError(
                f"GlissandoConfig.decoder_fc must be {NUM_FEATURES + 1} positive widths, "
                f"got {self.decoder_fc}"
            )
        if self.pose_head not in POSE_HEAD_MODES:
            raise UserError(
                f"GlissandoConfig.pose_head must be one of {POSE_HEAD_MODES}, "
                f"got {self.pose_head!r}"
            )
        if self.rotation_repr not in ROTATION_REPRS:
            raise UserError(
                f"GlissandoConfig.rotation_repr must be one of {ROTATION_REPRS}, "
                f"got {self.rotation_repr!r}"
            )
        _check_positive("twist_bins", self.twist_bins)
        if not isinstance(self.axis_bins, int) or isinstance(self.axis_bins, bool):
            raise UserError(f"GlissandoConfig.axis_bins must be an integer, got {self.axis_bins!r}")
        if self.axis_bins < 0 or self.axis_bins > 4096:
            raise UserError(
                f"GlissandoConfig.axis_bins must be 0 (regress the axis) or 1..4096 directions, "
                f"got {self.axis_bins}"
            )
        if self.axis_bins and self.rotation_repr != "axis_twist":
            raise UserError(
                "GlissandoConfig.axis_bins classifies the axis of rotation_repr='axis_twist' "
                f"only, got rotation_repr={self.rotation_repr!r} (set axis_bins to 0)"
            )
        if self.nocs_to_pose and not (self.nocs_head and self.pose_head == "image"):
            raise UserError(
                "GlissandoConfig.nocs_to_pose feeds the NOCS head's map to the image pose head: "
                f"it needs nocs_head=True and pose_head='image', got nocs_head={self.nocs_head}, "
                f"pose_head={self.pose_head!r}"
            )
        if self.image_pose_source not in IMAGE_POSE_SOURCES:
            raise UserError(
                f"GlissandoConfig.image_pose_source must be one of {IMAGE_POSE_SOURCES}, "
                f"got {self.image_pose_source!r}"
            )
        if self.image_pose_source != "bottleneck" and self.pose_head != "image":
            raise UserError(
                "GlissandoConfig.image_pose_source is read by pose_head='image' only, got "
                f"pose_head={self.pose_head!r}"
            )
        if self.rotation_frame not in ROTATION_FRAMES:
            raise UserError(
                f"GlissandoConfig.rotation_frame must be one of {ROTATION_FRAMES}, "
                f"got {self.rotation_frame!r}"
            )
        if self.pose_prior and self.num_categories == 0:
            raise UserError(
                "GlissandoConfig.pose_prior needs the category (the means are per category): "
                "set num_categories"
            )
        if self.pose_prior and self.pose_head == "none":
            raise UserError(
                "GlissandoConfig.pose_prior needs a pose head (pose_head='none' predicts no pose)"
            )
        if len(self.pose_hidden) == 0 or any(d <= 0 for d in self.pose_hidden):
            raise UserError("GlissandoConfig.pose_hidden must be non-empty positive widths")
        if any(d <= 0 for d in self.scale_hidden):
            raise UserError("GlissandoConfig.scale_hidden must be positive widths")
        _check_positive("image_pose_pool", self.image_pose_pool)
        for name in ("default_scale", "init_scale", "init_depth_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise UserError(f"GlissandoConfig.{name} must be a positive number, got {value}")
        _check_positive("gn_max_groups", self.gn_max_groups)
        _check_positive("gn_min_group_channels", self.gn_min_group_channels)

    # ------------------------------------------------------------------------------------------
    @property
    def feature_strides(self) -> tuple[int, ...]:
        """Strides (crop pixels per feature cell) of Feature 1..4: decoder groups 2..5."""
        return (8, 4, 2, 1)

    def feature_channels(self) -> tuple[int, ...]:
        """Channels of Feature 1..4 (decoder groups 2..5)."""
        c = self.unet_base_channels
        return (8 * c, 4 * c, 2 * c, c)

    def encoder_level_strides(self) -> tuple[int, ...]:
        """Stride (crop pixels per cell) of the decoder map that SA level 1.. samples, for the
        ``encoder_transform_levels`` levels with RoI features: 1, 2, 4, 8 (, 16)."""
        return tuple(2**level for level in range(self.encoder_transform_levels))

    def encoder_level_channels(self) -> tuple[int, ...]:
        """Channels of the decoder map that SA level 1.. samples (``c * stride``)."""
        return tuple(self.unet_base_channels * s for s in self.encoder_level_strides())

    def roi_box_sizes(self) -> tuple[float, ...]:
        """RoI box side (crop pixels) per SA level with RoI features, finest first."""
        if self.roi_box_size is None:
            return tuple(float(s) for s in self.encoder_level_strides())
        return tuple(float(b) for b in self.roi_box_size)

    def hierarchy_spec(self) -> dict:
        """Keyword arguments of `glissando.ops.build_point_hierarchy` (loaders compute the same)."""
        return {
            "npoints": list(self.sa_npoints),
            "radii": list(self.sa_radii),
            "nsamples": list(self.sa_nsamples),
        }

    def legacy_roi(self) -> GlissandoConfig:
        """This config with the encoder-side transform of earlier versions: SA levels 1-4 only
        and one bilinear sample at each projected point (a one-cell box, sampling ratio 1)."""
        return self.replace(encoder_transform_levels=4, roi_box_size=None, roi_sampling_ratio=1)

    def replace(self, **changes: Any) -> GlissandoConfig:
        """A copy with some fields changed (validated)."""
        unknown = set(changes) - set(_field_names())
        if unknown:
            raise UserError(f"GlissandoConfig has no field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    # --- serialisation ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain Python types only (lists, not tuples), JSON-ready."""
        out = {}
        for name in _field_names():
            out[name] = _to_plain(getattr(self, name))
        return out

    @classmethod
    def from_dict(cls, data: dict) -> GlissandoConfig:
        """Inverse of `to_dict`. Unknown keys raise `UserError` naming them; missing keys take
        their defaults: those of today, or for a dict without a field of `ADDED_FIELDS` (written
        before it existed) that field's former value and the `FORMER_DEFAULTS` of then. A value
        error about a field the dict does not set says so."""
        if not isinstance(data, dict):
            raise UserError(f"GlissandoConfig.from_dict expects a dict, got {type(data).__name__}")
        known = set(_field_names())
        unknown = sorted(set(data) - known)
        if unknown:
            raise UserError(
                f"unknown GlissandoConfig key(s) {unknown}; known keys: {sorted(known)}"
            )
        for name, value in data.items():
            _check_dict_value(name, value)
        # A dict written before a field existed means the behaviour of then, not the new default.
        former: dict[str, Any] = {}
        for field, value in ADDED_FIELDS.items():
            if field not in data:
                former.update({field: value, **FORMER_DEFAULTS.get(field, {})})
        missing = sorted(known - set(data))
        data = {**{k: v for k, v in former.items() if k not in data}, **data}
        try:
            return cls(**{k: _tuple(v) for k, v in data.items()})
        except UserError as err:
            unset = [name for name in missing if f"GlissandoConfig.{name} " in str(err)]
            if not unset:
                raise
            raise UserError(
                f"{err} ({', '.join(unset)}: not in the dict, so the default was used; a config "
                "saved by Glissando sets every field)"
            ) from err

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_json(cls, text: str) -> GlissandoConfig:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UserError(f"GlissandoConfig JSON is not valid JSON: {exc}") from exc
        return cls.from_dict(data)

    # --- presets ---------------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> GlissandoConfig:
        """The paper's NOCS network (the defaults): ~67 M parameters."""
        return cls()

    @classmethod
    def pix3d(cls) -> GlissandoConfig:
        """The paper's Pix3D variant: 256x192 (W x H) crops and 10,000 points."""
        return cls(image_size=(192, 256), num_points=10_000)

    @classmethod
    def demo(cls) -> GlissandoConfig:
        """Narrow network for a 2-core CPU: 64x64 crops, 512 points, latent 64."""
        return cls(
            image_size=(64, 64),
            num_points=512,
            unet_base_channels=8,
            latent_dim=64,
            sa_npoints=(256, 128, 64, 32, 8),
            sa_radii=(0.1, 0.15, 0.25, 0.4, 0.7),
            sa_nsamples=(16, 16, 16, 16, 8),
            sa_mlps=((16, 32), (32, 64), (64, 128), (128, 128), (128, 256)),
            transform_channels=16,
            transform_pool=2,
            transform_dims=(64, 64, 64, 64),
            decoder_fc=(64, 128, 256, 256, 512),
            pose_hidden=(256, 128, 64, 32),
            scale_hidden=(64, 32),
        )

    @classmethod
    def tiny(cls) -> GlissandoConfig:
        """For unit tests: 32x32 crops, 64 points, a few hundred thousand parameters at most."""
        return cls(
            image_size=(32, 32),
            num_points=64,
            unet_base_channels=3,
            latent_dim=16,
            sa_npoints=(32, 16, 8, 4, 2),
            sa_radii=(0.2, 0.3, 0.4, 0.6, 0.9),
            sa_nsamples=(8, 8, 4, 4, 2),
            sa_mlps=((8, 16), (16, 16), (16, 32), (32, 32), (32, 64)),
            transform_channels=8,
            transform_pool=2,
            transform_dims=(16, 16, 16, 16),
            decoder_fc=(32, 64, 64, 128, 128),
            pose_hidden=(64, 32, 32, 16),
            scale_hidden=(32, 16),
            gn_min_group_channels=2,
        )


#: Largest crop side a config dict may ask for (pixels): the crop is allocated per object
#: before the network runs, and no weight's shape depends on it (the paper: 128).
MAX_DICT_IMAGE_SIDE = 4096


def _check_dict_value(name: str, value: Any) -> None:
    """A value of a config dict read from a file (`GlissandoConfig.from_dict`) is of the kind of
    the field's default (an integer, a finite number, a bool, a name, lists of them), or None
    where the field allows it, before any of it is used; ``UserError`` naming the field."""
    default = getattr(GlissandoConfig, name)

    def same_kind(v: Any, d: Any) -> bool:
        if isinstance(d, bool):
            return isinstance(v, bool)
        if isinstance(d, int):
            return isinstance(v, int) and not isinstance(v, bool)
        if isinstance(d, float):
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if isinstance(d, str):
            return isinstance(v, str)
        if isinstance(d, tuple):
            return isinstance(v, list | tuple) and all(same_kind(x, d[0]) for x in v)
        return True

    if name == "image_size":
        sides = [value] if isinstance(value, int) and not isinstance(value, bool) else value
        ok = same_kind(sides, (1,)) and all(0 < v <= MAX_DICT_IMAGE_SIDE for v in sides)
        if not ok:
            raise UserError(
                f"GlissandoConfig.image_size must be an int or (H, W) ints of at most "
                f"{MAX_DICT_IMAGE_SIDE} pixels, got {value!r:.80}"
            )
        return
    if value is None and "None" in str(_FIELD_TYPES.get(name)):
        return
    if not same_kind(value, default):
        raise UserError(
            f"GlissandoConfig.{name} must be of the kind of its default {_to_plain(default)!r} "
            f"(same types, finite numbers), got {value!r:.80}"
        )


def _field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(GlissandoConfig)]


_FIELD_TYPES = {f.name: f.type for f in dataclasses.fields(GlissandoConfig)}


def _to_plain(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_to_plain(v) for v in value]
    return value


def _as_hw(size: Any) -> tuple[int, int]:
    if isinstance(size, int) and not isinstance(size, bool):
        return (size, size)
    size = _tuple(size)
    if (
        not isinstance(size, tuple)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in size)
    ):
        raise UserError(f"GlissandoConfig.image_size must be an int or (H, W) ints, got {size!r}")
    return size


def _check_positive(name: str, value: Any) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise UserError(f"GlissandoConfig.{name} must be a positive integer, got {value!r}")
