"""The checkpoint contract: every bad input is one CheckpointError naming file, field, expectation."""

import json
import shutil

import pytest

from memvln_edge.checkpoint import load_checkpoint
from memvln_edge.errors import CheckpointError


@pytest.fixture
def ckpt_copy(tiny_ckpt, tmp_path):
    dst = tmp_path / "ckpt"
    shutil.copytree(tiny_ckpt, dst)
    return dst


def edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_tiny_checkpoint_loads(tiny_ckpt):
    ckpt = load_checkpoint(tiny_ckpt)
    assert len(ckpt.action_token_ids) == 10 and len(set(ckpt.action_token_ids)) == 10
    assert ckpt.spec.pyramid.counts == (2, 2, 4)
    assert ckpt.vision.factor == 32 and ckpt.vision.patch_dim == 3 * 2 * 16 * 16
    assert len(ckpt.digest()) == 64 and ckpt.digest() == load_checkpoint(tiny_ckpt).digest()


def test_sharded_checkpoint_loads(tmp_path):
    from memvln_export.tiny import make_checkpoint

    path = make_checkpoint(tmp_path / "sharded", "tiny", seed=0, shard_size="300KB")
    assert (path / "model.safetensors.index.json").is_file()
    ckpt = load_checkpoint(path)
    assert len(ckpt.weight_files) > 1


def _set(*keys, value):
    def fn(d):
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return fn


CASES = [
    ("config.json", _set("model_type", value="llama"), "model_type"),
    ("config.json", _set("vision_config", "patch_size", value=0), "vision_config.patch_size"),
    ("config.json", _set("image_token_id", value=99999), "image token id"),
    ("memvln.json", _set("action_tokens", value=["a"] * 3), "action_tokens"),
    ("memvln.json", _set("action_tokens", 3, value="<|act_stop|>"), "duplicates"),
    ("memvln.json", _set("action_tokens", 0, value="go forward now"), "exactly one token"),
    ("memvln.json", _set("pyramid", "resolutions", value=[512, 250, 128]), "multiples of 32"),
    ("memvln.json", _set("pyramid", "counts", value=[4, -1, 2]), "non-negative"),
    ("memvln.json", _set("pyramid", "variant", value="spiral"), "variant"),
    ("memvln.json", _set("pyramid", "sizes", value=[1]), "unknown key"),
    ("memvln.json", _set("colour", value="red"), "unknown key"),
    ("memvln.json", _set("prompt", value="no placeholders"), "prompt"),
]


@pytest.mark.parametrize("name, edit, needle", CASES, ids=[c[2] for c in CASES])
def test_bad_fields(ckpt_copy, name, edit, needle):
    edit_json(ckpt_copy / name, edit)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ckpt_copy)
    msg = str(err.value)
    assert needle in msg and name in msg and "\n" not in msg and "expected" in msg


@pytest.mark.parametrize(
    "missing",
    ["config.json", "memvln.json", "tokenizer.json", "tokenizer_config.json", "model.safetensors"],
)
def test_missing_files(ckpt_copy, missing):
    (ckpt_copy / missing).unlink()
    with pytest.raises(CheckpointError, match="missing|no model.safetensors"):
        load_checkpoint(ckpt_copy)


def test_missing_dir(tmp_path):
    with pytest.raises(CheckpointError, match="not a directory"):
        load_checkpoint(tmp_path / "nope")


def test_invalid_json(ckpt_copy):
    (ckpt_copy / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="invalid JSON"):
        load_checkpoint(ckpt_copy)


def test_pickle_weights_are_refused(ckpt_copy):
    (ckpt_copy / "model.safetensors").unlink()
    (ckpt_copy / "pytorch_model.bin").write_bytes(b"\x80\x04not really")
    with pytest.raises(CheckpointError, match="pickle formats are refused"):
        load_checkpoint(ckpt_copy)


def test_corrupt_safetensors(ckpt_copy):
    (ckpt_copy / "model.safetensors").write_bytes(b"\xff" * 16)
    with pytest.raises(CheckpointError, match="safetensors"):
        load_checkpoint(ckpt_copy)


def test_defaults_fill_missing_fields(ckpt_copy):
    edit_json(ckpt_copy / "memvln.json", lambda d: [d.pop("prompt"), d["pyramid"].pop("variant")])
    ckpt = load_checkpoint(ckpt_copy)
    assert ckpt.spec.pyramid.variant == "ascending" and "{instruction}" in ckpt.spec.prompt
