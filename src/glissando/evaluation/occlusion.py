"""The occlusion study (paper Table 7, docs/evaluation.md): ``occlusion_images`` random images of
the split (default 2,000, seeded; every object of a drawn image is evaluated; the list is written to
``occlusion_images.json``), evaluated without occlusion and with a black block of 1/3 at the
bottom, centre, left, right or top (the loader's ``occlusion`` option; ``occlusion_on`` "crop":
1/3 of the object's crop, "image": 1/3 of the full frame), Chamfer and 10deg10cm per case.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from glissando.data.augment import OCCLUSIONS
from glissando.evaluation.inference import predict_dataset
from glissando.evaluation.records import aggregate, object_metrics

#: The occlusion protocol's defaults: the paper's 2K images, drawn with this seed.
OCCLUSION_IMAGES = 2000
OCCLUSION_SEED = 0


def occlusion_samples(dataset, split: str, n_images: int, seed: int):
    """The occlusion protocol's sample: every object of ``n_images`` random images of ``dataset``
    (`glissando.data.samples.image_list`), as ``(Subset, sample list)``. A dataset that cannot
    name its samples' images has one object per image (Pix3D, Objectron frames): ``n_images``
    random samples then, and the list is None."""
    import torch

    from glissando.data import samples
    from glissando.data.registry import subset

    if not callable(getattr(dataset, "sample_names", None)):
        chosen = subset(dataset, n_images, seed)
        if not isinstance(chosen, torch.utils.data.Subset):
            chosen = torch.utils.data.Subset(dataset, list(range(len(dataset))))
        return chosen, None
    listed = samples.image_list(dataset, split, n_images, seed)
    return samples.select_samples(dataset, listed, where="occlusion images"), listed


def occlusion_rows(model, load, present, batch_size, num_workers, device, say):
    """Paper Table 7: ``{case: overall metrics}`` for no occlusion on the study's images
    (``"none"``), each block position of :data:`glissando.data.augment.OCCLUSIONS` and their
    average (``"average over occlusions"``; the paper's "overall", equal-size cases)."""
    rows: dict[str, Mapping] = {}
    for where in (None, *OCCLUSIONS):
        say(f"evaluate: occlusion {where or 'none'}")
        occluded, _ = predict_dataset(model, load(where), batch_size, num_workers, device)
        object_metrics(occluded)
        rows[where or "none"] = aggregate(occluded, present)["overall"]
    occluded_values = [rows[w] for w in OCCLUSIONS]
    rows["average over occlusions"] = {
        k: float(np.mean([v[k] for v in occluded_values if k in v]))
        for k in ("chamfer_x1000", "acc_10deg10cm")
        if any(k in v for v in occluded_values)
    }
    return rows


def occlusion_study(
    model,
    data_cfg: Mapping,
    split: str,
    model_config,
    present: Sequence[str],
    out_dir: Path,
    *,
    occlusion_images: int,
    occlusion_on: str,
    max_samples: int | None,
    batch_size: int,
    num_workers: int,
    device: str,
    say: Callable[[str], None],
) -> tuple[dict[str, Mapping], dict[str, Any]]:
    """The whole study of the module docstring on ``split``, built with the checkpoint's
    evaluation ``data_cfg`` (:func:`glissando.evaluation.run.evaluation_data_config`):
    ``(rows, protocol)``, the rows of :func:`occlusion_rows` and the ``occlusion_protocol``
    section of metrics.json (the drawn sample list written to ``out_dir/occlusion_images.json``
    when the dataset names its images). The images are drawn from the split without occlusion;
    each case has the loader's ``occlusion`` option with the block on ``occlusion_on``;
    ``max_samples`` caps the objects of each case as in the rest of the evaluation.
    """
    import torch

    from glissando.data.registry import subset
    from glissando.data.samples import select_samples, write_sample_list
    from glissando.train.data import build_dataset

    def build(where: str | None):
        cfg = dict(data_cfg, occlusion=where, occlusion_on=occlusion_on)
        # The evaluated objects: no training-only filters (glissando.evaluation.run).
        return build_dataset(cfg, split, model_config, training=False, training_filters=False)

    plain = build(None)
    chosen, listed = occlusion_samples(plain, split, occlusion_images, OCCLUSION_SEED)
    info: dict[str, Any] = {
        "images": occlusion_images,
        "objects": len(chosen),
        "block_on": occlusion_on,
        "seed": OCCLUSION_SEED,
    }
    if listed is not None:
        write_sample_list(out_dir / "occlusion_images.json", listed)
        info["images_drawn"] = len({e["image"] for e in listed["samples"]})
        info["sample_list"] = "occlusion_images.json"

    def load_occluded(where):
        dataset = build(where)
        if listed is not None:
            dataset = select_samples(dataset, listed, where="occlusion images")
        else:
            dataset = torch.utils.data.Subset(dataset, chosen.indices)
        return subset(dataset, max_samples, 1234)

    rows = occlusion_rows(model, load_occluded, present, batch_size, num_workers, device, say)
    return rows, info
