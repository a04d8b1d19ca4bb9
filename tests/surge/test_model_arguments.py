"""Building and loading SurGe from bad configs and files: every error names the key (and the file),
shows the value and says what is allowed; save_pretrained commits a checkpoint folder atomically."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from surge import CheckpointError, ConvStackL, DINOv2Encoder, NAD, SurGe
from surge.models.configs import surge_config, tiny_config
from surge.validation import InvalidArgument

ROOT = Path(__file__).resolve().parents[2]
MISSING = object()


def config_with(path: str, value, decoder: str = "NAD") -> dict:
    """tiny_config with the dotted ``path`` set to ``value`` (MISSING deletes it)."""
    config = tiny_config(decoder)
    *parents, last = path.split(".")
    target = config
    for part in parents:
        target = target[part]
    if value is MISSING:
        del target[last]
    else:
        target[last] = value
    return config


# (class, dotted key, value, error, message): the message starts with the dotted key.
CONFIG_CASES = [
    ("type", "concat_uv", "no", TypeError, r"concat_uv must be a bool \(true or false\), got 'no'"),
    ("type", "concat_uv", [True, "no", True, True, True], TypeError, r"concat_uv\[1\] must be a bool"),
    ("type", "num_tokens_range", "ab", TypeError, "num_tokens_range must be a list of 2, got 'ab'"),
    ("type", "num_tokens_range", [16.0, 36], TypeError, r"num_tokens_range\[0\] must be an int, got 16.0"),
    ("type", "encoder", ["DINOv2Encoder"], TypeError, r"encoder must be a mapping, got list \['DINOv2Encoder'\]"),
    ("type", "points_head", "NAD", TypeError, "points_head must be a mapping, got str 'NAD'"),
    ("type", "encoder.backbone", 14, TypeError, "encoder.backbone must be a DINOv2 name or a mapping"),
    ("type", "encoder.backbone.depth", "two", TypeError, "encoder.backbone.depth must be an int, got 'two'"),
    ("type", "encoder.pretrained", "yes", TypeError, "encoder.pretrained must be a bool"),
    ("type", "encoder.frozen", 1, TypeError, "encoder.frozen must be a bool"),
    ("type", "encoder.weights", 3, TypeError, "encoder.weights must be a string, got 3"),
    ("type", "points_head.depth", "three", TypeError, "points_head.depth must be an int, got 'three'"),
    ("type", "points_head.qk_norm", "no", TypeError, "points_head.qk_norm must be a bool"),
    ("type", "points_head.rope", None, TypeError, "points_head.rope must be a bool"),
    ("type", "points_head.embed_dim", "wide", TypeError, "points_head.embed_dim must be a list, got 'wide'"),
    ("type", "points_head.kernel_size", 3.0, TypeError, "points_head.kernel_size must be an int or a pair of ints, got 3.0"),
    ("type", "points_head.fused_attention", "on", TypeError, "points_head.fused_attention must be a bool"),
    ("type", "points_head.attention_backend", 1, TypeError, "points_head.attention_backend must be a string"),
    ("type", "points_head.mlp_ratio", "4", TypeError, "points_head.mlp_ratio must be a number, got '4'"),
    ("choice", "remap_output", "log", ValueError, "remap_output must be one of 'linear', 'exp', got 'log'"),
    ("choice", "encoder.type", "ViT", ValueError, "encoder.type must be one of 'ConvStack', 'ConvStackL', 'DINOv2Encoder', 'DPTHead', 'NAD', 'ViTHead', got 'ViT'"),
    ("choice", "encoder.type", MISSING, ValueError, "encoder.type must be one of .*, got None"),
    ("choice", "encoder.backbone", "dinov3", ValueError, "encoder.backbone must be one of 'dinov2_vitb14'"),
    ("choice", "encoder.reduction", "max", ValueError, "encoder.reduction must be one of 'sum', 'mean', None, got 'max'"),
    ("choice", "encoder.autocast_dtype", "fp8", ValueError, "encoder.autocast_dtype must be one of"),
    ("choice", "encoder.backbone.ffn", "moe", ValueError, "encoder.backbone.ffn must be one of 'mlp', 'swiglu'"),
    ("choice", "points_head.upsample_mode", "cubic", ValueError, "points_head.upsample_mode must be one of 'conv_transpose'"),
    ("choice", "points_head.upsample_refine_padding_mode", "mirror", ValueError, "points_head.upsample_refine_padding_mode must be one of 'zeros'"),
    ("choice", "points_head.norm_layer", "batch_norm", ValueError, "points_head.norm_layer must be one of None, 'layer_norm', 'rms_norm'"),
    ("choice", "points_head.act_layer", "tanh", ValueError, "points_head.act_layer must be one of 'relu', 'elu', 'gelu', got 'tanh'"),
    ("key", "encoder.depth", 3, ValueError, r"encoder.depth is not an argument of DINOv2Encoder \(its arguments: backbone,"),
    ("key", "points_head.heads", 3, ValueError, r"points_head.heads is not an argument of NAD"),
    ("key", "encoder.backbone.layers", 3, ValueError, r"encoder.backbone.layers is not an argument of ViTConfig"),
    ("key", "points_head.dim_in", MISSING, ValueError, r"points_head must give 'dim_in' \(NAD needs them\)"),
    ("range", "num_tokens_range", [0, 36], ValueError, r"num_tokens_range\[0\] must be an int >= 1, got 0"),
    ("range", "num_tokens_range", [36, 16], ValueError, r"num_tokens_range must be \[low, high\] with low <= high, got \[36, 16\]"),
    ("range", "encoder.intermediate_layers", 0, ValueError, r"encoder.intermediate_layers must be a count of last blocks in \[1, 2\]"),
    ("range", "encoder.intermediate_layers", [1, 1], ValueError, "encoder.intermediate_layers must list distinct block indices in increasing order"),
    ("range", "encoder.intermediate_layers", [0, 2], ValueError, r"encoder.intermediate_layers\[1\] must be a block index of this 2-block ViT, in \[0, 1\]"),
    ("range", "encoder.dim_out", 0, ValueError, "encoder.dim_out must be an int >= 1, got 0"),
    ("range", "encoder.image_std", [0.2, 0.0, 0.2], ValueError, r"encoder.image_std\[1\] must be a finite number > 0, got 0.0"),
    ("range", "encoder.backbone.num_heads", 5, ValueError, "encoder.backbone.num_heads must divide embed_dim = 24, got 5"),
    ("range", "encoder.backbone.embed_dim", 0, ValueError, "encoder.backbone.embed_dim must be an int >= 1, got 0"),
    ("range", "points_head.depth", -1, ValueError, "points_head.depth must be an int >= 0, got -1"),
    ("range", "points_head.head_dim", 0, ValueError, "points_head.head_dim must be an int >= 1, got 0"),
    ("range", "points_head.head_dim", 6, ValueError, r"points_head.head_dim\[0\] must divide embed_dim\[0\] = 16, got 6"),
    ("range", "points_head.head_dim", 2, ValueError, r"points_head.head_dim\[0\] must be divisible by 4 for 2-D RoPE"),
    ("range", "points_head.kernel_size", 1, ValueError, "points_head.kernel_size must be >= 2 on every axis, got 1"),
    ("range", "points_head.dilation", 0, ValueError, "points_head.dilation must be >= 1 on every axis, got 0"),
    ("range", "points_head.mlp_ratio", 0.0, ValueError, "points_head.mlp_ratio must be a finite number > 0, got 0.0"),
    ("range", "points_head.mlp_ratio", 0.01, ValueError, "points_head.mlp_ratio must give every stage an MLP of >= 1 channel"),
    ("range", "points_head.rope_temperature_scale", float("nan"), ValueError, "points_head.rope_temperature_scale must be a finite number > 0, got nan"),
    ("range", "points_head.upsample_refine_kernel_size", 2, ValueError, "points_head.upsample_refine_kernel_size must be an odd int"),
    ("range", "points_head.dim_in", [None, 2, 2, 2, 2], ValueError, r"points_head.dim_in\[0\] must be an int >= 1: the first stage needs an input feature"),
    ("range", "points_head.embed_dim", [16, 0, 8, 8, 4], ValueError, r"points_head.embed_dim\[1\] must be an int >= 1, got 0"),
    ("length", "concat_uv", [True, False], ValueError, r"concat_uv must have 5 entries, got \[True, False\]"),
    ("length", "points_head.depth", [1, 1], ValueError, r"points_head.depth must be one value or a list of one per stage \(5\), got \[1, 1\]"),
    ("length", "points_head.dim_out", [None, 3], ValueError, r"points_head.dim_out must be one value or a list of one per stage \(5\)"),
    ("length", "points_head.embed_dim", [], ValueError, r"points_head.embed_dim must have at least 1 entry"),
    ("length", "encoder.image_mean", [0.5, 0.5], ValueError, "encoder.image_mean must have 3 entries"),
    ("type", "points_head", None, TypeError, "points_head must be a mapping, got NoneType None"),
    ("key", "points_head", MISSING, ValueError, r"must give 'points_head' \(SurGe needs them\)"),
    # what the encoder and the UV feed each stage, and the point map out of the last one
    ("fit", "encoder.dim_out", 7, ValueError, r"points_head.dim_in\[0\] must be 9: SurGe feeds stage 0 7 encoder "
                                             r"channels \(encoder.dim_out\) \+ 2 UV channels \(concat_uv\), got 18"),
    ("fit", "points_head.dim_in", [5, 2, 2, 2, 2], ValueError, r"points_head.dim_in\[0\] must be 18: .*, got 5"),
    ("fit", "concat_uv", False, ValueError, r"points_head.dim_in\[0\] must be 16: SurGe feeds stage 0 16 encoder channels "
                                           r"\(encoder.dim_out\), got 18"),
    ("fit", "points_head.dim_in", [18, None, 2, 2, 2], ValueError, r"points_head.dim_in\[1\] must be 2: SurGe feeds stage 1 "
                                                                  r"2 UV channels \(concat_uv\), got None"),
    ("fit", "points_head.dim_out", [None, None, None, None, 4], ValueError,
     r"points_head.dim_out\[-1\] must be 3: the last stage outputs the point map \(x, y, z\), got 4"),
    ("fit", "points_head.dim_out", None, ValueError, r"points_head.dim_out\[-1\] must be 3: .*, got None"),
]


@pytest.mark.parametrize("kind, key, value, error, message", CONFIG_CASES,
                         ids=[f"{c[0]}-{c[1]}-{i}" for i, c in enumerate(CONFIG_CASES)])
def test_bad_config_is_refused_by_key(kind, key, value, error, message):
    with pytest.raises(error, match=message) as caught, torch.device("meta"):
        SurGe.from_config(config_with(key, value))
    assert isinstance(caught.value, InvalidArgument)


CONVSTACK_CASES = [
    ("points_head.kernel_size", 4, ValueError, "points_head.kernel_size must be an odd int"),
    ("points_head.kernel_size", "3", TypeError, "points_head.kernel_size must be an int, got '3'"),
    ("points_head.depth", [1, 1, 1], ValueError, r"points_head.depth must be one value or a list of one per stage \(5\)"),
    ("points_head.head_dim", 8, ValueError, "points_head.head_dim is not an argument of ConvStackL"),
]


@pytest.mark.parametrize("key, value, error, message", CONVSTACK_CASES)
def test_bad_convstack_config_is_refused_by_key(key, value, error, message):
    with pytest.raises(error, match=message), torch.device("meta"):
        SurGe.from_config(config_with(key, value, decoder="ConvStackL"))


def decoder_config(kind: str, dim_in: list, dim_out: int) -> dict:
    """A small decoder of ``kind`` taking ``dim_in`` (one per stage; one entry for single-level heads)."""
    staged = {"dim_in": dim_in, "dim_out": [None] * (len(dim_in) - 1) + [dim_out]}
    return {
        "NAD": {"type": "NAD", **staged, "embed_dim": [8] * len(dim_in), "depth": 1, "head_dim": 4, "kernel_size": 3},
        "ConvStackL": {"type": "ConvStackL", **staged, "embed_dim": [8] * len(dim_in), "depth": 1},
        "ConvStack": {"type": "ConvStack", **staged, "embed_dim": [8] * len(dim_in), "depth": 1, "head_depth": 1,
                      "upsample_mode": "nearest"},
        "DPTHead": {"type": "DPTHead", "dim_in": dim_in[0], "dim_out": dim_out, "features": 4, "out_channels": [4, 4, 4, 4]},
        "ViTHead": {"type": "ViTHead", "dim_in": dim_in[0], "dim_out": dim_out, "embed_dim": 8, "depth": 1, "num_heads": 2},
    }[kind]


@pytest.mark.parametrize("kind", ["NAD", "ConvStackL", "ConvStack", "DPTHead", "ViTHead"])
def test_every_decoder_must_take_what_the_encoder_and_uv_feed_it(kind):
    generator = torch.Generator().manual_seed(int(torch.randint(0, 2**31, ())))
    width = int(torch.randint(3, 20, (), generator=generator))  # the encoder's feature width, fresh each run
    stages = 1 if kind in ("DPTHead", "ViTHead") else 5
    uv = [bool(f) for f in torch.randint(0, 2, (stages,), generator=generator)] if stages > 1 else [True]
    expected = [width + 2 * uv[0]] + [2 if with_uv else None for with_uv in uv[1:]]
    config = {"encoder": {"type": "DINOv2Encoder", "backbone": {"embed_dim": 24, "depth": 1, "num_heads": 2},
                          "intermediate_layers": 1, "dim_out": width},
              "points_head": decoder_config(kind, expected, 3), "concat_uv": uv if stages > 1 else True,
              "num_tokens_range": [16, 36]}
    model = SurGe.from_config(copy.deepcopy(config)).eval()
    model.points_head.set_attention(backend="torch") if kind == "NAD" else None
    assert model(torch.rand(1, 3, 28, 28), 16)["points"].shape == (1, 28, 28, 3)
    assert model.infer(torch.rand(3, 28, 28), num_tokens=16)["points"].shape == (28, 28, 3)  # every head, not only NAD's

    stage = int(torch.randint(0, stages, (), generator=generator)) if uv[0] else 0
    while expected[stage] is None:  # a stage fed nothing may keep a projection: pick one that is fed
        stage = (stage + 1) % stages
    wrong = list(expected)
    wrong[stage] = expected[stage] + int(torch.randint(1, 5, (), generator=generator))
    name = rf"points_head\.dim_in\[{stage}\]" if stages > 1 else r"points_head\.dim_in"
    with pytest.raises(ValueError, match=rf"{name} must be {expected[stage]}: SurGe feeds stage {stage} .*, got {wrong[stage]}"), \
            torch.device("meta"):
        SurGe.from_config({**config, "points_head": decoder_config(kind, wrong, 3)})
    name = r"points_head\.dim_out\[-1\]" if stages > 1 else r"points_head\.dim_out"
    with pytest.raises(ValueError, match=rf"{name} must be 3: the last stage outputs the point map"), torch.device("meta"):
        SurGe.from_config({**config, "points_head": decoder_config(kind, expected, 4)})


def test_from_config_takes_a_mapping_of_the_constructor_arguments():
    with pytest.raises(TypeError, match=r"config must be a mapping, got list"):
        SurGe.from_config([tiny_config()])
    with pytest.raises(ValueError, match=r"decoder is not an argument of SurGe \(its arguments: encoder, points_head"):
        SurGe.from_config({**tiny_config(), "decoder": "NAD"})


def test_per_stage_flags_are_kept_as_bools_and_change_only_their_stages():
    model = SurGe.from_config(config_with("concat_uv", [True, False, True, False, False]))
    assert model.concat_uv == [True, False, True, False, False] and model.config["concat_uv"] == model.concat_uv
    features = model.decoder_features(torch.rand(1, 3, 28, 28), 16)
    assert [None if f is None else f.shape[-1] for f in features] == [18, None, 2, None, None]


def test_the_paper_config_builds_and_its_helpers_check_their_arguments():
    with torch.device("meta"):
        SurGe.from_config(surge_config())
    with pytest.raises(ValueError, match="decoder must be one of 'NAD', 'ConvStackL', got 'UNet'"):
        surge_config(decoder="UNet")
    with pytest.raises(TypeError, match="widths must be a list"):
        surge_config(widths=1024)
    with pytest.raises(ValueError, match="width must be an int >= 1"):
        tiny_config(width=0)


def test_module_methods_check_their_arguments():
    with torch.device("meta"):
        model = SurGe.from_config(tiny_config())
    with pytest.raises(TypeError, match="enable must be a bool"):
        model.set_grad_checkpointing("yes")
    with pytest.raises(TypeError, match="fused must be a bool"):
        model.points_head.set_attention(fused=1)
    with pytest.raises(TypeError, match="backend must be a string"):
        model.points_head.set_block_tail(backend=3)
    with pytest.raises(ValueError, match="dim_in"):
        NAD(dim_in=[None], dim_out=[3], embed_dim=[8], head_dim=8)
    with pytest.raises(ValueError, match="embed_dim must have at least 1 entry"):
        ConvStackL(dim_in=[], dim_out=[], embed_dim=[])
    with pytest.raises(TypeError, match="backbone must be a DINOv2 name"):
        DINOv2Encoder(backbone=None)


# ---- loading ------------------------------------------------------------------------------------


@pytest.fixture
def checkpoint(tmp_path):
    model = SurGe.from_config(tiny_config())
    return model.save_pretrained(tmp_path / "ckpt")


def rewrite_config(folder: Path, change) -> None:
    config = json.loads((folder / "config.json").read_text())
    change(config)
    (folder / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize("change, message", [
    (lambda c: c.update(concat_uv="no"), "concat_uv must be a bool"),
    (lambda c: c["points_head"].update(depth="three"), "points_head.depth must be an int, got 'three'"),
    (lambda c: c.update(encoder=[1, 2]), r"encoder must be a mapping, got list \[1, 2\]"),
    (lambda c: c.update(num_tokens_range="ab"), "num_tokens_range must be a list of 2"),
    (lambda c: c.update(decoder="NAD"), r"decoder is not an argument of SurGe \(its arguments: encoder, points_head"),
])
def test_a_bad_config_file_names_the_file_and_the_key(checkpoint, change, message):
    rewrite_config(checkpoint, change)
    with pytest.raises(CheckpointError, match=r"ckpt[/\\]config\.json: cannot build the model: " + message):
        SurGe.from_pretrained(checkpoint)


def test_an_integer_tensor_does_not_load_into_a_float_weight(checkpoint):
    path = checkpoint / "model.safetensors"
    state = load_file(str(path))
    key = "points_head.stages.0.input_projection.weight"
    state[key] = torch.ones_like(state[key], dtype=torch.int32)
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=rf"model\.safetensors: key '{key}' holds torch.int32 values, the model's tensor is torch.float32"):
        SurGe.from_pretrained(checkpoint)


def test_a_lower_precision_checkpoint_loads(checkpoint):
    path = checkpoint / "model.safetensors"
    state = {k: v.half() for k, v in load_file(str(path)).items()}
    save_file(state, str(path))
    loaded = SurGe.from_pretrained(checkpoint)
    key = "points_head.stages.0.input_projection.weight"
    assert loaded.state_dict()[key].dtype == torch.float32
    torch.testing.assert_close(loaded.state_dict()[key], state[key].float(), rtol=0, atol=0)


def test_loading_arguments_are_checked(checkpoint):
    with pytest.raises(TypeError, match="strict must be a bool"):
        SurGe.from_pretrained(checkpoint, strict="no")
    with pytest.raises(ValueError, match=r"map_location must name a torch device such as 'cpu', .*, got 'gpu0'"):
        SurGe.from_pretrained(checkpoint, map_location="gpu0")
    with pytest.raises(TypeError, match=r"map_location must be a torch.device or a device string"):
        SurGe.from_pretrained(checkpoint, map_location=["cpu"])
    assert SurGe.from_pretrained(checkpoint, map_location=torch.device("cpu")).device.type == "cpu"


# ---- save_pretrained: one atomic commit per folder -------------------------------------------------


def perturbed(model: SurGe, amount: float) -> SurGe:
    with torch.no_grad():
        for p in model.parameters():
            p.add_(amount)
    return model


def same_weights(a: SurGe, b: SurGe) -> bool:
    return all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


def test_save_over_an_existing_checkpoint_replaces_it_whole(checkpoint):
    old = SurGe.from_pretrained(checkpoint)
    (checkpoint / ".model.safetensors.abc.tmp").write_bytes(b"x" * 1000)  # an older writer's leftover
    new = perturbed(SurGe.from_pretrained(checkpoint), 0.5)
    new.save_pretrained(checkpoint)
    assert sorted(p.name for p in checkpoint.iterdir()) == ["config.json", "model.safetensors"]
    assert same_weights(SurGe.from_pretrained(checkpoint), new) and not same_weights(old, new)
    assert [p.name for p in checkpoint.parent.iterdir() if p.name.startswith(".")] == []


def test_save_refuses_a_folder_with_other_files(checkpoint):
    (checkpoint / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="'notes.txt'.*new or empty folder"):
        SurGe.from_pretrained(checkpoint).save_pretrained(checkpoint)
    assert (checkpoint / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("dies_in", ["weights", "config", "commit"])
def test_an_interrupted_save_leaves_the_previous_checkpoint(checkpoint, monkeypatch, dies_in):
    import safetensors.torch

    from surge import atomic

    old = SurGe.from_pretrained(checkpoint)
    new = perturbed(SurGe.from_pretrained(checkpoint), 1.0)
    real_save = safetensors.torch.save_file

    def save_half(state, path, metadata=None):
        real_save(state, path, metadata=metadata)
        Path(path).write_bytes(Path(path).read_bytes()[:100])
        raise KeyboardInterrupt

    def die(*args, **kwargs):
        raise KeyboardInterrupt

    if dies_in == "weights":
        monkeypatch.setattr(safetensors.torch, "save_file", save_half)
    elif dies_in == "config":
        monkeypatch.setattr(Path, "write_text", die)
    else:
        monkeypatch.setattr(atomic, "_commit", die)
    with pytest.raises(KeyboardInterrupt):
        new.save_pretrained(checkpoint)
    monkeypatch.undo()
    assert same_weights(SurGe.from_pretrained(checkpoint), old)
    assert [p.name for p in checkpoint.parent.iterdir() if p.name.startswith(".")] == []


KILLED_SAVE = textwrap.dedent(
    """
    import os, signal, sys, torch
    import safetensors.torch
    from surge import SurGe
    real_save = safetensors.torch.save_file
    def save_and_die(state, path, metadata=None):
        real_save(state, path, metadata=metadata)
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) // 2)
        os.kill(os.getpid(), signal.SIGKILL)
    safetensors.torch.save_file = save_and_die
    model = SurGe.from_pretrained(sys.argv[1])
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    model.save_pretrained(sys.argv[1])
    """
)


@pytest.mark.slow  # a fresh interpreter that imports torch: about 4 s
def test_a_kill_in_the_middle_of_save_pretrained_loads_the_old_checkpoint_and_the_next_save_recovers(checkpoint):
    old = SurGe.from_pretrained(checkpoint)
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, "-c", KILLED_SAVE, str(checkpoint)], env=env, capture_output=True, timeout=300)
    assert result.returncode == -signal.SIGKILL, result.stderr.decode()[-2000:]
    leftovers = [p for p in checkpoint.parent.iterdir() if p.name.startswith(".ckpt.partial-")]
    assert len(leftovers) == 1  # the half-written staging folder: hidden, never loaded
    assert same_weights(SurGe.from_pretrained(checkpoint), old)
    new = perturbed(SurGe.from_pretrained(checkpoint), 2.0)
    new.save_pretrained(checkpoint)
    assert same_weights(SurGe.from_pretrained(checkpoint), new)
    assert [p.name for p in checkpoint.parent.iterdir() if p.name.startswith(".")] == []
