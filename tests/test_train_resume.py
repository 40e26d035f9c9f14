"""``glissando train --resume`` of a finished run with changed settings (issue 27)."""

from __future__ import annotations

from pathlib import Path

import pytest

from _synth_fixture import tiny_data_root, tiny_overrides
from glissando.errors import UserError
from glissando.train import fit, load_config
from glissando.train.callbacks import read_metrics_csv

tiny_data = pytest.fixture(scope="module")(tiny_data_root)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.slow
def test_finished_run_resumed_with_more_epochs_trains_every_epoch_asked(tiny_data, tmp_path):
    """A run whose last.ckpt was written when training ended (checkpoint_every_n_steps larger
    than the run), resumed with a larger trainer.max_epochs, trains the missing epochs in full:
    the same steps and losses as a run asked for that many epochs from the start."""
    settings = {"trainer.checkpoint_every_n_steps": 1000, "trainer.val_every_n_epochs": 1}
    config = load_config(CONFIGS / "demo.yaml", tiny_overrides(tiny_data, **settings))
    run = tmp_path / "run"
    first = fit({**config, "trainer": {**config["trainer"], "max_epochs": 1}}, run)
    per_epoch = first["global_step"]
    assert per_epoch > 0
    # Another architecture is refused before any work (it failed inside Lightning's loading).
    changed = load_config(run / "config.yaml", ["model.latent_dim=32", "trainer.max_epochs=3"])
    with pytest.raises(UserError, match=r"another architecture .*model\.latent_dim: 16 -> 32"):
        fit(changed, run, resume=True)
    resumed = fit(load_config(run / "config.yaml", ["trainer.max_epochs=3"]), run, resume=True)
    assert resumed["resumed_from_step"] == per_epoch
    assert resumed["global_step"] == 3 * per_epoch, resumed
    reference = fit(
        {**config, "trainer": {**config["trainer"], "max_epochs": 3}}, tmp_path / "reference"
    )
    assert reference["global_step"] == resumed["global_step"]
    losses = dict(read_metrics_csv(run / "metrics.csv")["train/loss"])
    fresh = dict(read_metrics_csv(tmp_path / "reference" / "metrics.csv")["train/loss"])
    assert sorted(losses) == sorted(fresh) == list(range(3 * per_epoch))
    for step in fresh:
        assert losses[step] == pytest.approx(fresh[step], rel=1e-4, abs=1e-5), step
