"""The reproduction benchmark: dataset, base config, variants, budget curve, the paper's rows.

Everything ``glissando reproduce`` trains is :data:`BASE_CONFIG` (``configs/reproduce/base.yaml``:
the paper network in the paper's setting, CPU-sized) plus one variant's ``--set`` overrides, on
the dataset that :data:`BENCHMARK_DATA` generates (the demo's synthetic NOCS-format set: train /
val / test instances disjoint), evaluated on its held-out ``camera_test`` split. Every variant
trains the base config's ``trainer.max_steps``; the budget curve trains the full model longer and
evaluates the checkpoints it keeps on the way (``trainer.save_at_steps``).

The paper's figures (:data:`PAPER_ROWS`) are transcribed from its Tables 3 and 5-8 (NOCS
synthetic data; Chamfer in the paper's "mm", which our ``chamfer_x1000`` reports on the same
scale, docs/metrics.md). docs/reproduction.md describes the benchmark and discusses the results.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from glissando.demo import DEMO_DATA

#: ``glissando.synth.generate.generate_dataset`` arguments of the benchmark's dataset: the demo's
#: (``glissando demo`` generates the same files, so ``--data runs/demo/data`` reuses them).
BENCHMARK_DATA: Mapping[str, Any] = DEMO_DATA
#: The base config, relative to the repository's ``configs/`` folder.
BASE_CONFIG = "reproduce/base.yaml"
TRAIN_SPLIT = "camera_train"
TEST_SPLIT = "camera_test"  # held-out instances
#: The test metrics a record keeps (``glissando.evaluation.records.OBJECT_METRICS`` names).
RECORD_METRICS = (
    "chamfer_x1000",
    "acc_10deg10cm",
    "app_0.2",
    "app_0.5",
    "rot_err_deg",
    "trans_err_cm",
    "scale_err_pct",
)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row of the reproduction: the base config with ``overrides`` (``--set`` strings)."""

    name: str  # run-id prefix: runs are ``{name}-s{seed}``
    label: str  # the paper's name for the row
    overrides: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    occlusion: bool = False  # also run the occlusion study on its test evaluation

    def run_id(self, seed: int) -> str:
        return f"{self.name}-s{seed}"


#: Every trained row; the full model is the reference of each table (latent 256, pose after the
#: shape decoder, EMD). Three seeds where a claim compares the full model's neighbours.
VARIANTS: tuple[Variant, ...] = (
    Variant("full", "Glissando-Net (EMD)", seeds=(0, 1, 2), occlusion=True),
    Variant(
        "net_star",
        "Glissando-Net* (no point encoder)",
        ("model.point_encoder=false", "loss.w_kld=0.0"),
        seeds=(0, 1, 2),
    ),
    Variant("disen", "Glissando-Net DisEn", ("model.encoder_transform=false",)),
    Variant("disde", "Glissando-Net DisDe", ("model.decoder_transform=false",), seeds=(0, 1, 2)),
    Variant("pose_image", "pose after the image encoder", ("model.pose_head=image",)),
    Variant("pose_joint", "pose in a single network", ("model.pose_head=joint",)),
    Variant(
        "no_pose",
        "without pose",
        ("model.pose_head=none", "loss.w_pose=0.0", "loss.w_scale=0.0"),
    ),
    Variant("latent_32", "latent 32", ("model.latent_dim=32",)),
    Variant("latent_64", "latent 64", ("model.latent_dim=64",)),
    Variant("latent_128", "latent 128", ("model.latent_dim=128",)),
    Variant("latent_512", "latent 512", ("model.latent_dim=512",)),
    # Squared Chamfer distances are about 10x smaller than EMD for the same clouds here (the
    # paper-weights run: training EMD 0.105, test Chamfer x1000 12.5): the demo's Chamfer weight
    # keeps the shape term's size.
    Variant("chamfer", "Glissando-Net (Chamfer)", ("loss.shape=chamfer", "loss.w_shape=1000.0")),
    # The full model with the paper's loss weights (its Eq. 1 values 1 / 100 / 100 and the scale
    # term's 10): what the base config's rebalanced weights are measured against.
    Variant(
        "paper_loss_weights",
        "Glissando-Net, the paper's loss weights",
        ("loss.w_shape=1.0", "loss.w_kld=100.0", "loss.w_pose=100.0", "loss.w_scale=10.0"),
    ),
    # With the base config's KL weight (100x the shape weight, the paper's ratio) the training KL
    # fell to ~5e-6 within 80 steps (posterior collapse: z carries nothing, so the full model can
    # only equal Glissando-Net*). Shape:KL 1:1 tests whether a point encoder that is used helps.
    Variant("kl_weak", "Glissando-Net, KL weight 1/100 of the base", ("loss.w_kld=100.0",)),
)
VARIANTS_BY_NAME: Mapping[str, Variant] = {v.name: v for v in VARIANTS}
#: The latent length of the base config (the full model's row of the latent table).
BASE_LATENT = 256


@dataclasses.dataclass(frozen=True)
class Budget:
    """The budget curve: ``variant`` trained to ``max(steps)``, each step's checkpoint evaluated."""

    variant: str = "full"
    seed: int = 0
    steps: tuple[int, ...] = (250, 500, 1000, 2000, 4000)

    @property
    def run_id(self) -> str:
        return f"budget-{self.variant}-s{self.seed}"

    def point_id(self, step: int) -> str:
        return f"{self.run_id}-step{int(step):06d}"


BUDGET = Budget()


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One training run of the plan and the records it yields."""

    run_id: str
    variant: Variant
    seed: int
    overrides: tuple[str, ...]  # the variant's plus the seed (and the budget's steps)
    records: tuple[tuple[str, int | None], ...]  # (record id, snapshot step or None: last)
    baseline: bool = False  # its evaluation also fits the category-mean baseline


BASELINE_ID = "baseline"


def plan() -> list[RunSpec]:
    """Every run in the order ``glissando reproduce`` takes them: each variant's first seed, the
    budget curve, then the extra seeds (a partial reproduction answers most questions early)."""
    first, extra = [], []
    for variant in VARIANTS:
        for index, seed in enumerate(variant.seeds):
            run_id = variant.run_id(seed)
            spec = RunSpec(
                run_id,
                variant,
                seed,
                (*variant.overrides, f"seed={seed}", f"name=reproduce-{run_id}"),
                ((run_id, None),),
                baseline=variant.name == "full" and seed == 0,
            )
            (first if index == 0 else extra).append(spec)
    variant = VARIANTS_BY_NAME[BUDGET.variant]
    steps = sorted(BUDGET.steps)
    budget = RunSpec(
        BUDGET.run_id,
        variant,
        BUDGET.seed,
        (
            *variant.overrides,
            f"seed={BUDGET.seed}",
            f"name=reproduce-{BUDGET.run_id}",
            f"trainer.max_steps={steps[-1]}",
            f"trainer.save_at_steps=[{', '.join(str(s) for s in steps)}]",
        ),
        tuple((BUDGET.point_id(s), s) for s in steps),
    )
    return [*first, budget, *extra]


# --------------------------------------------------------------------------------------------------
# The paper's rows (NOCS synthetic data)

#: ``{variant: {table: {metric: value}}}``; metrics as in our records (fractions for accuracies,
#: Chamfer x1000 for the paper's "mm").
PAPER_ROWS: Mapping[str, Mapping[str, Mapping[str, float]]] = {
    "full": {
        "Table 8": {"chamfer_x1000": 0.62, "acc_10deg10cm": 0.3186},
        "Table 3": {"acc_10deg10cm": 0.3186, "app_0.2": 0.4711, "app_0.5": 0.6665},
        "Tables 5-6": {
            "chamfer_x1000": 0.81,
            "app_0.5": 0.5850,
            "app_0.2": 0.3550,
            "acc_10deg10cm": 0.1850,
        },
    },
    "net_star": {
        "Table 8": {"chamfer_x1000": 3.14, "acc_10deg10cm": 0.2121},
        "Table 3": {"acc_10deg10cm": 0.2121, "app_0.2": 0.3055, "app_0.5": 0.4947},
    },
    "disen": {"Table 8": {"chamfer_x1000": 0.94, "acc_10deg10cm": 0.2498}},
    "disde": {"Table 8": {"chamfer_x1000": 3.44, "acc_10deg10cm": 0.0206}},
    "pose_image": {
        "Tables 5-6": {
            "chamfer_x1000": 0.81,
            "app_0.5": 0.5350,
            "app_0.2": 0.3060,
            "acc_10deg10cm": 0.1567,
        }
    },
    "no_pose": {"Tables 5-6": {"chamfer_x1000": 0.83}},
    "pose_joint": {
        "Tables 5-6": {
            "chamfer_x1000": 0.80,
            "app_0.5": 0.4976,
            "app_0.2": 0.2534,
            "acc_10deg10cm": 0.1020,
        }
    },
    "latent_32": {
        "Tables 5-6": {
            "chamfer_x1000": 0.98,
            "app_0.5": 0.5250,
            "app_0.2": 0.2850,
            "acc_10deg10cm": 0.0667,
        }
    },
    "latent_64": {
        "Tables 5-6": {
            "chamfer_x1000": 0.90,
            "app_0.5": 0.5767,
            "app_0.2": 0.3083,
            "acc_10deg10cm": 0.1450,
        }
    },
    "latent_128": {
        "Tables 5-6": {
            "chamfer_x1000": 0.87,
            "app_0.5": 0.5733,
            "app_0.2": 0.3117,
            "acc_10deg10cm": 0.1683,
        }
    },
    "latent_512": {
        "Tables 5-6": {
            "chamfer_x1000": 0.81,
            "app_0.5": 0.5883,
            "app_0.2": 0.3450,
            "acc_10deg10cm": 0.1791,
        }
    },
    "chamfer": {"Table 3": {"acc_10deg10cm": 0.3122, "app_0.2": 0.3425, "app_0.5": 0.5402}},
}
#: Paper Table 1, synthetic data, Chamfer "mm" of cup (our mug), bottle and camera.
PAPER_TABLE1_SYNTHETIC: Mapping[str, Mapping[str, float]] = {
    "full": {"mug": 0.39, "bottle": 0.81, "camera": 0.69},
    "net_star": {"mug": 2.15, "bottle": 2.78, "camera": 5.33},
    "chamfer": {"mug": 0.41, "bottle": 1.22, "camera": 0.75},
}
