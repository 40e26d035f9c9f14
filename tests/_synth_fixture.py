"""Helpers shared by the training / evaluation / demo tests: a tiny synthetic dataset and configs.

Make the fixture in a test module with
``tiny_data = pytest.fixture(scope="module")(tiny_data_root)``:
module-scoped, so each test file generates its dataset once (a few seconds).
"""

from __future__ import annotations

import os
from pathlib import Path

#: Arguments of generate_dataset for the tests' dataset: ~18 training objects, 6 categories.
TINY_DATA = dict(
    scenes_train=2,
    scenes_val=1,
    scenes_test=1,
    images_per_scene=3,
    instances_per_category=(3, 2, 2),
    seed=0,
    workers=1,
)


def tiny_overrides(root: Path, **extra) -> list[str]:
    """``--set`` values for a few-step run of GlissandoConfig.tiny() on the tiny dataset."""
    values = {
        "model.preset": "tiny",
        "data.root": str(root),
        "data.num_workers": 0,
        "data.train_splits": "[camera_train]",
        "data.val_split": "camera_val",
        "trainer.accelerator": "cpu",
        "trainer.batch_size": 4,
        "trainer.max_epochs": 2,
        "trainer.log_every_n_steps": 1,
        "trainer.checkpoint_every_n_steps": 2,
        "trainer.progress_bar": "none",
        "optim.lr": 3e-3,
        "optim.milestones": "[]",
        "optim.gammas": "[]",
        "optim.warmup_steps": 0,
        "loss.shape": "chamfer",
        # The paper's weights and no augmentation, whatever configs/demo.yaml tunes for its run.
        "loss.w_shape": 1.0,
        "loss.w_kld": 100.0,
        "loss.w_pose": 100.0,
        "loss.w_scale": 10.0,
        "loss.pose_form": "coupled",
        "loss.rotation_weight": 1.0,
        "loss.rotation_loss": "per_point",
        "loss.w_rotation": 1.0,
        "loss.w_category": 0.0,
        "data.augment": False,
        # ... and the paper's network (the demo trains Glissando-Net* with extras).
        "model.point_encoder": True,
        "model.input_masked": False,
        "model.image_norm": "group",
        "model.num_categories": 0,
        "model.category_to_decoder": False,
        "model.category_templates": False,
        "model.category_input": False,
        "model.rotation_frame": "camera",
        "model.rotation_repr": "quaternion",
        "model.pose_prior": False,
        "model.image_pose_source": "bottleneck",
        "model.image_pose_pool": 4,
    }
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]


def tiny_data_root(tmp_path_factory):
    """Root of a tiny generated NOCS-format dataset (with its own loader cache)."""
    from glissando.synth.generate import generate_dataset

    root = tmp_path_factory.mktemp("synth") / "data"
    cache = root.parent / "cache"
    previous = os.environ.get("GLISSANDO_CACHE")
    os.environ["GLISSANDO_CACHE"] = str(cache)
    generate_dataset(root, **TINY_DATA)
    yield root
    if previous is None:
        os.environ.pop("GLISSANDO_CACHE", None)
    else:
        os.environ["GLISSANDO_CACHE"] = previous
