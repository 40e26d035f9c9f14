"""Safe weights on disk (glissando.weights): round trips, checkpoints, and files that lie."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from glissando.errors import UserError
from glissando.model import GlissandoConfig, GlissandoNet
from glissando.model.config import MAX_NUM_POINTS
from glissando.weights import (
    convert_checkpoint,
    load_model,
    load_pretrained,
    load_training_checkpoint,
    save_pretrained,
)

CATEGORIES = ["bottle", "bowl", "camera", "can", "laptop", "mug"]


def _random_model(seed: int = 0, **changes) -> GlissandoNet:
    torch.manual_seed(seed)
    model = GlissandoNet(GlissandoConfig.tiny().replace(**changes)).eval()
    with torch.no_grad():  # perturb every parameter so that no default init hides a mix-up
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


def _inputs(config: GlissandoConfig, batch: int = 3, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    h, w = config.image_size
    image = torch.rand(batch, 3, h, w, generator=generator)
    K = torch.tensor([[40.0, 0, (w - 1) / 2], [0, 40.0, (h - 1) / 2], [0, 0, 1]]).expand(
        batch, 3, 3
    )
    return image, K


def _outputs(model, inputs):
    with torch.inference_mode():
        out = model(*inputs)
    return [out.points, out.quaternion, out.rotation, out.translation, out.scale]


def _assert_same_outputs(a, b, inputs):
    for x, y in zip(_outputs(a, inputs), _outputs(b, inputs)):
        assert torch.equal(x, y)


def _fake_checkpoint(model, path: Path, categories=CATEGORIES) -> Path:
    """The layout of docs/internals.md (Lightning's own keys plus ours, plain types only)."""
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    state["loss.some_buffer"] = torch.zeros(2)  # other modules' entries are ignored
    torch.save(
        {
            "epoch": 3,
            "global_step": 120,
            "pytorch-lightning_version": "2.5.0",
            "state_dict": state,
            "hyper_parameters": {
                "model": model.config.to_dict(),
                "categories": list(categories),
                "train": {"optim": {"lr": 1e-4}},
            },
        },
        path,
    )
    return path


def test_save_load_round_trip_gives_identical_outputs(tmp_path):
    model = _random_model()
    save_pretrained(model, tmp_path / "w", CATEGORIES)
    loaded, meta = load_pretrained(tmp_path / "w")
    _assert_same_outputs(model, loaded, _inputs(model.config))
    assert meta["categories"] == CATEGORIES
    assert GlissandoConfig.from_dict(meta["model"]) == model.config
    config = json.loads((tmp_path / "w" / "config.json").read_text())
    assert config["format"] == "glissando-weights" and config["version"] == 1
    assert config["normalization"] == {
        "mean": list(model.config.image_mean),
        "std": list(model.config.image_std),
    }
    # A different model's weights really differ (the comparison above can fail).
    other = _random_model(seed=5)
    assert not torch.equal(
        _outputs(model, _inputs(model.config))[0], _outputs(other, _inputs(model.config))[0]
    )


def test_load_accepts_the_config_file_path(tmp_path):
    model = _random_model()
    save_pretrained(model, tmp_path, ["mug"])
    loaded, _ = load_model(tmp_path / "config.json")
    _assert_same_outputs(model, loaded, _inputs(model.config))


def test_truncated_safetensors_names_the_file(tmp_path):
    save_pretrained(_random_model(), tmp_path, CATEGORIES)
    weights = tmp_path / "model.safetensors"
    data = weights.read_bytes()
    for cut in (len(data) - 100, 40, 4):
        weights.write_bytes(data[:cut])
        with pytest.raises(UserError, match=r"model\.safetensors.*(truncated|not a safetensors)"):
            load_pretrained(tmp_path)


def test_random_bytes_as_weights_name_the_file(tmp_path):
    save_pretrained(_random_model(), tmp_path, CATEGORIES)
    (tmp_path / "model.safetensors").write_bytes(bytes(range(256)) * 50)
    with pytest.raises(UserError, match=r"model\.safetensors"):
        load_pretrained(tmp_path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ('{"architectures": ["BertModel"], "hidden_size": 768}', "not a Glissando weights config"),
        (
            '{"format": "glissando-weights", "version": 7, "model": {}}',
            "unsupported weights version",
        ),
        ('{"format": "glissando-weights", "version": 1, "model": {"nope": 1}}', "invalid"),
        ("not json at all", "not valid JSON"),
        ("[1, 2, 3]", "not a Glissando weights config"),
    ],
)
def test_config_of_another_format_names_the_file(tmp_path, content, message):
    save_pretrained(_random_model(), tmp_path, CATEGORIES)
    (tmp_path / "config.json").write_text(content)
    with pytest.raises(UserError, match=rf"config\.json.*{message}"):
        load_pretrained(tmp_path)


def test_weights_of_another_architecture_are_rejected(tmp_path):
    save_pretrained(_random_model(), tmp_path, CATEGORIES)
    config = json.loads((tmp_path / "config.json").read_text())
    config["model"]["num_points"] = 32  # the saved output layer has 64 * 3 outputs
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(UserError, match=r"model\.safetensors.*shape"):
        load_pretrained(tmp_path)


def test_missing_files_are_reported(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_pretrained(tmp_path / "nowhere")
    save_pretrained(_random_model(), tmp_path, CATEGORIES)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(UserError, match="missing model.safetensors"):
        load_pretrained(tmp_path)


def test_training_checkpoint_loads_and_converts(tmp_path):
    model = _random_model()
    checkpoint = _fake_checkpoint(model, tmp_path / "last.ckpt")
    loaded, meta = load_training_checkpoint(checkpoint)
    _assert_same_outputs(model, loaded, _inputs(model.config))
    assert meta["categories"] == CATEGORIES
    convert_checkpoint(checkpoint, tmp_path / "exported")
    converted, meta2 = load_pretrained(tmp_path / "exported")
    _assert_same_outputs(model, converted, _inputs(model.config))
    assert meta2 == {k: v for k, v in meta.items() if k != "train"}  # the folder has no config
    assert meta["train"] == {"optim": {"lr": 0.0001}}
    dispatched, _ = load_model(checkpoint)
    _assert_same_outputs(model, dispatched, _inputs(model.config))


class _RunsCode:
    """Unpickling this would call exec(): a checkpoint with code in it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def test_pickle_with_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "marker.txt"
    model = _random_model()
    path = tmp_path / "evil.ckpt"
    torch.save(
        {
            "state_dict": {f"model.{k}": v for k, v in model.state_dict().items()},
            "hyper_parameters": {"model": model.config.to_dict(), "payload": _RunsCode(marker)},
        },
        path,
    )
    with pytest.raises(UserError, match=r"evil\.ckpt.*refused"):
        load_training_checkpoint(path)
    assert not marker.exists()


def test_random_file_as_checkpoint_names_the_file(tmp_path):
    path = tmp_path / "random.ckpt"
    path.write_bytes(bytes(range(256)) * 10)
    with pytest.raises(UserError, match=r"random\.ckpt"):
        load_model(path)
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    with pytest.raises(UserError, match=r"empty\.ckpt"):
        load_model(empty)


def test_checkpoint_without_glissando_hyper_parameters_is_rejected(tmp_path):
    path = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"layer.weight": torch.zeros(2)}, "hyper_parameters": {}}, path)
    with pytest.raises(UserError, match=r"other\.ckpt.*hyper_parameters"):
        load_training_checkpoint(path)


def test_bare_safetensors_file_asks_for_the_folder(tmp_path):
    save_pretrained(_random_model(), tmp_path / "w", CATEGORIES)
    copy = tmp_path / "weights.safetensors"
    copy.write_bytes((tmp_path / "w" / "model.safetensors").read_bytes())
    with pytest.raises(UserError, match="no model config"):
        load_model(copy)


def test_cli_converts_a_training_checkpoint(tmp_path, capsys):
    from glissando import cli

    model = _random_model()
    checkpoint = _fake_checkpoint(model, tmp_path / "epoch=3.ckpt")
    out = tmp_path / "weights"
    args = ["export", str(checkpoint), "--format", "safetensors", "--out", str(out)]
    assert cli.main(args) == 0
    converted, meta = load_pretrained(out)
    _assert_same_outputs(model, converted, _inputs(model.config))
    assert meta["categories"] == CATEGORIES
    (tmp_path / "junk.ckpt").write_bytes(b"junk" * 100)
    args = ["export", str(tmp_path / "junk.ckpt"), "--format", "safetensors", "--out", str(out)]
    assert cli.main(args) == 2
    assert "junk.ckpt" in capsys.readouterr().err


def test_config_asking_for_more_than_its_file_holds_is_refused_before_allocation(tmp_path):
    """A config.json (or checkpoint) asking for more points than its file holds: the tensor
    shapes are compared on a meta-device model first, and the message names the tensor. (2e9
    points, a 144 GB decoder, is refused earlier by the bound on num_points.)"""
    model = _random_model()
    save_pretrained(model, tmp_path / "w", CATEGORIES)
    config_path = tmp_path / "w" / "config.json"
    meta = json.loads(config_path.read_text())
    meta["model"]["num_points"] = MAX_NUM_POINTS
    config_path.write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"config\.json|model\.safetensors: tensor .* has shape"):
        load_pretrained(tmp_path / "w")
    checkpoint = _fake_checkpoint(model, tmp_path / "big.ckpt")
    data = torch.load(checkpoint, weights_only=True)
    data["hyper_parameters"]["model"]["num_points"] = MAX_NUM_POINTS
    torch.save(data, checkpoint)
    with pytest.raises(UserError, match=r"big\.ckpt: tensor .* has shape"):
        load_training_checkpoint(checkpoint)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\x89PNG\r\n\x1a\n" + bytes(100), "it is a PNG image"),
        (b"\x08\x08\x12\x07pytorch" + bytes(50), "it is an ONNX model"),
        (bytes(range(250, 256)) * 20, "not a known format .*fa fb fc fd"),
        (b"model: {preset: demo}\n", "it is a text file"),
        (b"", "the file is empty"),
        (b"\x80\x02" + bytes(30), "not a readable PyTorch checkpoint .corrupt or truncated"),
    ],
)
def test_files_that_are_not_checkpoints_say_what_they_are(tmp_path, content, message):
    """Random bytes, an image or an ONNX model given as a checkpoint: the message says what the
    file is, not that it holds pickled code (it holds none)."""
    path = tmp_path / "thing.ckpt"
    path.write_bytes(content)
    with pytest.raises(UserError, match=rf"thing\.ckpt: .*{message}") as error:
        load_training_checkpoint(path)
    assert "pickled objects" not in str(error.value) and "refused" not in str(error.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"version": True}, r"unsupported weights version True"),
        ({"model": {"num_points": 10**30}}, r"num_points must be at most 100,000 points"),
        ({"model": {"unet_base_channels": 2_000_000_000}}, r"asks for a network that cannot"),
    ],
)
def test_weights_configs_found_by_the_fuzz_sweep(tmp_path, change, message):
    """Values of tools/cli_fuzz.py's field sweep that were accepted (version True == 1) or ended
    in an internal error (sizes past any tensor, even on the meta device)."""
    save_pretrained(_random_model(), tmp_path / "w", CATEGORIES)
    path = tmp_path / "w" / "config.json"
    meta = json.loads(path.read_text())
    for key, value in change.items():
        meta[key] = {**meta[key], **value} if isinstance(value, dict) else value
    path.write_text(json.dumps(meta))
    with pytest.raises(UserError, match=message):
        load_pretrained(tmp_path / "w")
