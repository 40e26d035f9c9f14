"""The synthetic generator's frames: what a scene holds and what each view sees, sampled from the
seeds of :mod:`glissando.synth.generate` (its module docstring: every frame is a pure function of
the arguments, the split, the scene and the image), plus the configuration and the constants the
written dataset is described by.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from glissando.categories import NOCS_CATEGORIES, NOCS_SYNSETS, category_id
from glissando.errors import UserError
from glissando.synth.shapes import (
    DISTRACTOR_SYNSET,
    SPLITS,
    ShapeMesh,
    distractor_shape,
    instance_model_id,
    instance_shape,
)

#: CAMERA intrinsics (docs/formats.md 1.4) and image size (width, height).
CAMERA_K = np.array([[577.5, 0.0, 319.5], [0.0, 577.5, 239.5], [0.0, 0.0, 1.0]])
IMAGE_SIZE = (640, 480)
#: Metric bbox diagonal (metres) drawn uniformly per category: realistic object sizes.
METRIC_DIAGONAL_RANGE: dict[str, tuple[float, float]] = {
    "bottle": (0.18, 0.34),
    "bowl": (0.13, 0.26),
    "camera": (0.12, 0.22),
    "can": (0.10, 0.20),
    "laptop": (0.33, 0.48),
    "mug": (0.12, 0.18),
}
_DISTRACTOR_DIAGONAL = (0.06, 0.25)


@dataclass
class GenerateConfig:
    """Arguments of a generation run (all of them except ``workers`` decide the output).

    Attributes:
        scenes: scenes per split, ``{"train": N, "val": M, "test": K}``.
        images_per_scene: views rendered of each scene.
        instances_per_category: shape instances per category in each split's model set.
        seed: dataset seed.
        min_objects, max_objects: category objects per scene (uniform count).
        max_distractors: distractors (class 0) per scene, uniform in 0..max.
        renderer: ``"auto"``, ``"gl"`` or ``"embree"``.
    """

    scenes: dict = field(default_factory=lambda: {"train": 8, "val": 2, "test": 2})
    images_per_scene: int = 4
    instances_per_category: dict = field(default_factory=lambda: {"train": 16, "val": 4, "test": 4})
    seed: int = 0
    min_objects: int = 1
    max_objects: int = 5
    max_distractors: int = 2
    renderer: str = "auto"

    def validate(self) -> None:
        """Raise :class:`UserError` naming the bad argument."""
        for name, mapping in (
            ("scenes", self.scenes),
            ("instances_per_category", self.instances_per_category),
        ):
            if set(mapping) != set(SPLITS):
                raise UserError(f"{name} must give a count for each of {SPLITS}, got {mapping}")
            for split, n in mapping.items():
                if not isinstance(n, (int, np.integer)) or n < 0:
                    raise UserError(f"{name}[{split!r}] must be an integer >= 0, got {n!r}")
        for split in SPLITS:
            if self.scenes[split] > 0 and self.instances_per_category[split] < 1:
                raise UserError(
                    f"instances_per_category[{split!r}] must be >= 1 when the split has scenes"
                )
        if max(self.scenes.values()) > 99999:
            raise UserError("at most 99999 scenes per split (5-digit scene folders)")
        if not 1 <= self.images_per_scene <= 9999:
            raise UserError(f"images_per_scene must be in 1..9999, got {self.images_per_scene}")
        if not 1 <= self.min_objects <= self.max_objects:
            raise UserError(
                f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}"
            )
        if self.max_objects + self.max_distractors > 254:
            raise UserError("at most 254 instances per frame (mask ids 1..254)")
        if self.max_distractors < 0:
            raise UserError(f"max_distractors must be >= 0, got {self.max_distractors}")
        if self.renderer not in ("auto", "gl", "embree"):
            raise UserError(f"renderer must be auto, gl or embree, got {self.renderer!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise UserError(f"seed must be an integer >= 0, got {self.seed!r}")

    def identity(self) -> dict:
        """The JSON-able arguments that decide the output (written to the manifest)."""
        d = asdict(self)
        d["scenes"] = {s: int(d["scenes"][s]) for s in SPLITS}
        d["instances_per_category"] = {s: int(d["instances_per_category"][s]) for s in SPLITS}
        d["seed"] = int(d["seed"])
        return d


# --------------------------------------------------------------------------------------------
# sampling


@dataclass
class ObjectSpec:
    """One object of a frame.

    ``category`` is a NOCS name or ``"distractor"``; ``R``, ``t``, ``s`` the camera-frame pose
    (``x_cam = s R x_can + t``); ``key`` names the shape (for caching); ``material`` a
    :class:`glissando.synth.scene.Material`.
    """

    inst_id: int
    category: str
    class_id: int
    synset: str
    model_id: str
    key: tuple
    R: np.ndarray
    t: np.ndarray
    s: float
    material: object


@dataclass
class FrameSpec:
    """Everything about one frame except the pixels (see :func:`sample_frame`)."""

    split: str
    scene: int
    image: int
    objects: list
    scene_spec_kwargs: dict
    plane: object


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# Canonical +y (up) to world +z (the plane normal): x -> x, y -> z, z -> -y. A proper rotation.
_CANONICAL_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _random_color(rng: np.random.Generator, saturation=(0.0, 0.9), value=(0.15, 0.95)) -> tuple:
    import colorsys

    h = rng.random()
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h, s, v))


def _random_material(rng: np.random.Generator, plane: bool = False):
    from glissando.synth.scene import Material

    if plane:
        pattern = int(rng.choice([0, 1, 2, 3], p=[0.15, 0.3, 0.3, 0.25]))
        frequency = float(rng.uniform(1.0, 8.0))  # per metre
    else:
        pattern = int(rng.choice([0, 1, 2, 3, 4], p=[0.35, 0.15, 0.15, 0.15, 0.2]))
        frequency = float(rng.uniform(2.0, 10.0))
    return Material(
        color_a=_random_color(rng),
        color_b=_random_color(rng),
        pattern=pattern,
        frequency=frequency,
        phase=tuple(float(x) for x in rng.uniform(0.0, 1.0, 3) * np.array([6.28, 1.0, 6.28])),
        specular=float(rng.uniform(0.0, 0.6) if not plane else rng.uniform(0.0, 0.2)),
        shininess=float(rng.uniform(4.0, 64.0)),
    )


class ShapeLibrary:
    """Per-process cache of shapes and render meshes, keyed by ``(kind, ...)`` tuples."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self._shapes: dict[tuple, ShapeMesh] = {}
        self._meshes: dict[tuple, object] = {}

    def shape(self, key: tuple) -> ShapeMesh:
        if key not in self._shapes:
            if len(self._shapes) > 2048:
                self._shapes.clear()
                self._meshes.clear()
            if key[0] == "instance":
                _, category, split, index = key
                self._shapes[key] = instance_shape(category, split, index, self.seed)
            else:
                _, split_index, scene, k = key
                ss = np.random.SeedSequence([self.seed, 3, split_index, scene, k])
                self._shapes[key] = distractor_shape(np.random.default_rng(ss))
        return self._shapes[key]

    def render_mesh(self, key: tuple):
        from glissando.synth.scene import RenderMesh

        if key not in self._meshes:
            shape = self.shape(key)
            self._meshes[key] = RenderMesh.from_shape(shape.vertices, shape.faces)
        return self._meshes[key]


def _sample_scene(config: GenerateConfig, split: str, scene: int, library: ShapeLibrary) -> dict:
    """Scene content in the world frame (z up, plane z = 0): objects, materials, plane."""
    split_index = SPLITS.index(split)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1, split_index, scene]))
    n_inst = config.instances_per_category[split]
    n_obj = int(rng.integers(config.min_objects, config.max_objects + 1))
    n_dis = int(rng.integers(0, config.max_distractors + 1))
    entries = []
    for _ in range(n_obj):
        category = NOCS_CATEGORIES[int(rng.integers(len(NOCS_CATEGORIES)))]
        index = int(rng.integers(n_inst))
        s = float(rng.uniform(*METRIC_DIAGONAL_RANGE[category]))
        lie_down = category in ("bottle", "can") and rng.random() < 0.15
        entries.append((category, ("instance", category, split, index), s, lie_down, index))
    for k in range(n_dis):
        s = float(rng.uniform(*_DISTRACTOR_DIAGONAL))
        entries.append(
            ("distractor", ("distractor", split_index, scene, k), s, rng.random() < 0.3, k)
        )
    order = rng.permutation(len(entries))  # instance ids in random order, as in CAMERA
    placed = []
    radius = 0.08 + 0.06 * len(entries)
    for rank in order:
        category, key, s, lie_down, index = entries[rank]
        shape = library.shape(key)
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        tilt = _rotation_x(np.pi / 2) if lie_down else np.eye(3)
        R_world = _rotation_z(yaw) @ _CANONICAL_TO_WORLD @ tilt
        world = s * shape.vertices @ R_world.T
        foot = 0.5 * float(np.linalg.norm(world[:, :2].max(0) - world[:, :2].min(0)))
        lift = -float(world[:, 2].min())  # rest on the plane: lowest point at z = 0
        material = _random_material(rng)
        pos = None
        for _attempt in range(60):
            cand = rng.uniform(-radius, radius, 2)
            if all(np.linalg.norm(cand - p[0]) > 0.85 * (foot + p[1]) for p in placed):
                pos = cand
                break
        if pos is None:
            continue  # no room: drop the object (the scene just has fewer)
        centre_xy = 0.5 * (world[:, :2].max(0) + world[:, :2].min(0))
        t_world = np.array([pos[0] - centre_xy[0], pos[1] - centre_xy[1], lift])
        placed.append((pos, foot, category, key, s, R_world, t_world, material, index))
    centre = np.mean([p[0] for p in placed], axis=0) if placed else np.zeros(2)
    extent = max([np.linalg.norm(p[0] - centre) + p[1] for p in placed] + [0.1])
    return {
        "objects": placed,
        "centre": centre,
        "extent": extent,
        "plane_material": _random_material(rng, plane=True),
        "plane_angle": float(rng.uniform(0.0, 2.0 * np.pi)),
        "background_top": _random_color(rng, value=(0.3, 1.0)),
        "background_bottom": _random_color(rng, value=(0.1, 0.8)),
    }


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World -> OpenCV camera ``(R_wc, t_wc)``: x right, y down, z towards the target."""
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R_wc = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    c, s = np.cos(roll), np.sin(roll)
    R_wc = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_wc  # in-plane rotation
    return R_wc, -R_wc @ eye


def sample_frame(config: GenerateConfig, split: str, scene: int, image: int, library: ShapeLibrary):
    """Sample one frame's objects, poses (camera frame), materials, light and camera.

    Returns:
        A :class:`FrameSpec`; its objects' poses satisfy ``x_cam = s R x_can + t``.
    """
    from glissando.synth.scene import PlaneSpec

    content = _sample_scene(config, split, scene, library)
    split_index = SPLITS.index(split)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 2, split_index, scene, image]))
    elevation = np.deg2rad(rng.uniform(15.0, 75.0))
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    # Distance so that the scene roughly fills the view (vertical half-FOV ~22.6 deg), varied.
    distance = max(0.3, content["extent"] * 2.4 * rng.uniform(0.45, 0.95))
    target = np.array([*content["centre"], 0.0]) + np.array(
        [*rng.normal(0.0, 0.25 * content["extent"], 2), rng.uniform(0.0, 0.08)]
    )
    direction = np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    roll = np.deg2rad(rng.uniform(-20.0, 20.0))
    R_wc, t_wc = _look_at(target + distance * direction, target, roll)
    objects = []
    for inst_id, (_, _, category, key, s, R_world, t_world, material, index) in enumerate(
        content["objects"], start=1
    ):
        if category == "distractor":
            class_id, synset = 0, DISTRACTOR_SYNSET
            model_id = instance_model_id("distractor", split, scene * 1000 + index, config.seed)
        else:
            class_id, synset = category_id(NOCS_CATEGORIES, category), NOCS_SYNSETS[category]
            model_id = instance_model_id(category, split, index, config.seed)
        objects.append(
            ObjectSpec(
                inst_id,
                category,
                class_id,
                synset,
                model_id,
                key,
                R_wc @ R_world,
                R_wc @ t_world + t_wc,
                s,
                material,
            )
        )
    # Light from the upper hemisphere (world), expressed in the camera frame.
    light_el = np.deg2rad(rng.uniform(20.0, 85.0))
    light_az = rng.uniform(0.0, 2.0 * np.pi)
    light_world = np.array(
        [np.cos(light_el) * np.cos(light_az), np.cos(light_el) * np.sin(light_az), np.sin(light_el)]
    )
    tint = 1.0 - 0.25 * rng.random(3)
    kwargs = {
        "light_dir": tuple(float(x) for x in R_wc @ light_world),
        "light_color": tuple(float(x) for x in tint / tint.max()),
        "light_intensity": float(rng.uniform(0.45, 1.0)),
        "ambient": float(rng.uniform(0.15, 0.5)),
        "exposure": float(rng.uniform(0.8, 1.25)),
        "background_top": content["background_top"],
        "background_bottom": content["background_bottom"],
    }
    plane_R_world = _rotation_z(content["plane_angle"])
    plane = PlaneSpec(R_wc @ plane_R_world, t_wc.copy(), 4.0, content["plane_material"])
    return FrameSpec(split, scene, image, objects, kwargs, plane)
