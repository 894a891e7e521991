"""The checkpoint contract: every bad input is one CheckpointError naming file, field, expectation."""

import json
import os
import shutil
import struct

import numpy as np
import pytest

from memvln_edge.checkpoint import expected_tensors, load_checkpoint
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


# -- weights: every shard's header is read and checked before torch or safetensors sees it ------

EMBED = "model.language_model.embed_tokens.weight"
UP3 = "model.language_model.layers.2.mlp.up_proj.weight"


def read_header(path):
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def write_header(path, header, body):
    text = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(text)) + text + body)


def truncate(path, n_bytes):
    os.truncate(path, path.stat().st_size - n_bytes)


def edit_header(path, fn):
    header, body = read_header(path)
    fn(header)
    write_header(path, header, body)


def edit_tensors(path, fn):
    """Rewrite a shard with safetensors' own writer (numpy), tensors changed by fn."""
    from safetensors.numpy import load_file, save_file

    tensors = load_file(str(path))
    fn(tensors)
    save_file(tensors, str(path), metadata={"format": "pt"})


@pytest.fixture
def sharded_copy(ckpt_copy):
    """ckpt_copy split into two shards plus an index (vision in one, text in the other)."""
    from safetensors.numpy import load_file, save_file

    single = ckpt_copy / "model.safetensors"
    tensors = load_file(str(single))
    single.unlink()
    weight_map = {}
    for shard, keep in (
        ("model-00001-of-00002.safetensors", lambda k: k.startswith("model.visual.")),
        ("model-00002-of-00002.safetensors", lambda k: not k.startswith("model.visual.")),
    ):
        part = {k: v for k, v in tensors.items() if keep(k)}
        save_file(part, str(ckpt_copy / shard), metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(part, shard))
    index = {"metadata": {"total_size": 0}, "weight_map": weight_map}
    (ckpt_copy / "model.safetensors.index.json").write_text(json.dumps(index))
    return ckpt_copy


def weight_error(path) -> str:
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    msg = str(err.value)
    assert "\n" not in msg and "expected" in msg
    return msg


def test_headers_are_exposed_with_absolute_offsets(ckpt_copy):
    from safetensors.numpy import load_file

    ckpt = load_checkpoint(ckpt_copy)
    info = ckpt.tensors[UP3]
    want = load_file(str(ckpt_copy / "model.safetensors"))[UP3]
    assert (info.shard, info.dtype, info.shape) == (
        ckpt_copy / "model.safetensors",
        "F32",
        (128, 64),
    )
    with open(info.shard, "rb") as fh:
        fh.seek(info.start)
        assert fh.read(info.nbytes) == want.tobytes()
    assert set(ckpt.tensors) == set(expected_tensors(ckpt.config))


def test_sharded_headers_name_their_shard(sharded_copy):
    ckpt = load_checkpoint(sharded_copy)
    assert len(ckpt.weight_files) == 2
    assert ckpt.tensors[UP3].shard.name == "model-00002-of-00002.safetensors"
    assert ckpt.tensors["model.visual.pos_embed.weight"].shard.name.startswith("model-00001")


@pytest.mark.parametrize("attention_bias", [False, True])
def test_expected_tensors_are_what_transformers_loads(tiny_ckpt, attention_bias):
    """The contract's names and shapes against Qwen3VLForConditionalGeneration's state_dict."""
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    config = json.loads((tiny_ckpt / "config.json").read_text())
    config["text_config"]["attention_bias"] = attention_bias
    with torch.device("meta"):
        model = Qwen3VLForConditionalGeneration(Qwen3VLConfig(**config))
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert expected_tensors(config) == want


def test_truncated_shard(ckpt_copy):
    path = ckpt_copy / "model.safetensors"
    size = path.stat().st_size
    os.truncate(path, size - 1000)
    msg = weight_error(ckpt_copy)
    assert str(path) in msg and f"but the file has {size - 1000}" in msg
    assert "tensor '" in msg and "truncated download" in msg


def test_truncated_shard_of_an_index_names_that_shard(sharded_copy):
    path = sharded_copy / "model-00002-of-00002.safetensors"
    header, _ = read_header(path)
    last = max((k for k in header if k != "__metadata__"), key=lambda k: header[k]["data_offsets"])
    truncate(path, 10)
    msg = weight_error(sharded_copy)
    assert msg.startswith(f"{path}: tensor {last!r} ends at byte")


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda raw: raw[:5], "8-byte header length"),
        (lambda raw: struct.pack("<Q", 1 << 40) + raw[8:], "header length 1099511627776"),
        (lambda raw: struct.pack("<Q", len(raw)) + raw[8:], "the header ends at byte"),
        (lambda raw: raw[:8] + b"[" + raw[9:], "not valid JSON"),
        (lambda raw: raw[:8] + b"\xff" + raw[9:], "not valid JSON"),
    ],
    ids=["short", "huge-length", "length-past-end", "not-json", "not-utf8"],
)
def test_corrupt_header(ckpt_copy, damage, needle):
    path = ckpt_copy / "model.safetensors"
    path.write_bytes(damage(path.read_bytes()))
    msg = weight_error(ckpt_copy)
    assert msg.startswith(f"{path}: ") and needle in msg


def _offsets(delta_begin, delta_end):
    def fn(header):
        begin, end = header[UP3]["data_offsets"]
        header[UP3]["data_offsets"] = [begin + delta_begin, end + delta_end]

    return fn


HEADER_CASES = [
    (lambda h: h.update({"__metadata__": {"format": 1}}), "__metadata__", "object of strings"),
    (lambda h: h[UP3].update(dtype="Q4"), f"tensor {UP3!r} has dtype 'Q4'", "safetensors dtype"),
    (lambda h: h[UP3].update(shape=[128, -64]), f"tensor {UP3!r} has shape", "non-negative"),
    (lambda h: h[UP3].update(data_offsets=[5]), f"tensor {UP3!r} has data_offsets", "[begin, end]"),
    (_offsets(0, -4), f"tensor {UP3!r} spans 32764 bytes", "expected 32768"),
    (_offsets(40000, -40000), f"tensor {UP3!r} has data_offsets", "begin <= end"),
    (_offsets(-4, -4), f"tensor {UP3!r} begins at byte", "overlaps"),
    (_offsets(4, 4), "begins at byte", "back to back"),
    (lambda h: h.update(extra={"dtype": "U8", "shape": [0], "data_offsets": [0, 0]}), "", ""),
]


@pytest.mark.parametrize(
    "edit, where, needle",
    HEADER_CASES,
    ids=[
        "metadata",
        "dtype",
        "shape",
        "offsets",
        "size",
        "begin-after-end",
        "overlap",
        "gap",
        "extra",
    ],
)
def test_bad_header_entries(ckpt_copy, edit, where, needle):
    path = ckpt_copy / "model.safetensors"
    edit_header(path, edit)
    msg = weight_error(ckpt_copy)
    assert msg.startswith(f"{path}: ") and where in msg and needle in msg


def test_trailing_bytes_after_the_tensors(ckpt_copy):
    path = ckpt_copy / "model.safetensors"
    with open(path, "ab") as fh:
        fh.write(b"\0" * 16)
    assert "cover the file exactly" in weight_error(ckpt_copy)


def test_duplicate_header_key(ckpt_copy):
    path = ckpt_copy / "model.safetensors"
    header, body = read_header(path)
    text = json.dumps(header).encode()
    entry = json.dumps({UP3: header[UP3]})[1:-1].encode()
    text = text[:-1] + b", " + entry + b"}"
    path.write_bytes(struct.pack("<Q", len(text)) + text + body)
    assert "appears twice" in weight_error(ckpt_copy)


def test_missing_tensor(ckpt_copy):
    path = ckpt_copy / "model.safetensors"
    edit_tensors(path, lambda t: t.pop(UP3))
    msg = weight_error(ckpt_copy)
    assert msg.startswith(f"{path}: tensor {UP3!r} is missing")


def test_missing_tensor_of_an_index(sharded_copy):
    path = sharded_copy / "model-00002-of-00002.safetensors"
    edit_tensors(path, lambda t: t.pop(UP3))
    index = sharded_copy / "model.safetensors.index.json"
    edit_json(index, lambda d: d["weight_map"].pop(UP3))
    assert weight_error(sharded_copy).startswith(f"{index}: tensor {UP3!r} is missing")


def test_wrong_shape(ckpt_copy):
    path = ckpt_copy / "model.safetensors"
    edit_tensors(path, lambda t: t.update({UP3: np.zeros((128, 65), np.float32)}))
    msg = weight_error(ckpt_copy)
    assert msg == f"{path}: tensor {UP3!r} has shape [128, 65]; expected [128, 64] from config.json"


def test_integer_weights_are_refused(ckpt_copy):
    edit_tensors(
        ckpt_copy / "model.safetensors", lambda t: t.update({UP3: t[UP3].astype(np.int32)})
    )
    assert "expected a floating-point dtype" in weight_error(ckpt_copy)


def test_unexpected_tensor(ckpt_copy):
    extra = "model.language_model.layers.3.mlp.up_proj.weight"
    edit_tensors(ckpt_copy / "model.safetensors", lambda t: t.update({extra: t[UP3]}))
    assert f"tensor {extra!r} is not part of the Qwen3-VL model" in weight_error(ckpt_copy)


def test_index_naming_a_missing_shard(sharded_copy):
    path = sharded_copy / "model-00001-of-00002.safetensors"
    path.unlink()
    msg = weight_error(sharded_copy)
    assert msg.startswith(f"{path}: shard is missing") and "tensor 'model.visual." in msg


def test_index_and_shards_must_agree(sharded_copy):
    index = sharded_copy / "model.safetensors.index.json"
    edit_json(index, _set("weight_map", UP3, value="model-00001-of-00002.safetensors"))
    msg = weight_error(sharded_copy)
    assert msg.startswith(f"{sharded_copy / 'model-00002-of-00002.safetensors'}: tensor {UP3!r}")
    assert "puts it in model-00001-of-00002.safetensors" in msg


def test_index_naming_a_tensor_no_shard_has(sharded_copy):
    edit_tensors(sharded_copy / "model-00002-of-00002.safetensors", lambda t: t.pop(UP3))
    msg = weight_error(sharded_copy)
    assert msg.startswith(f"{sharded_copy / 'model-00002-of-00002.safetensors'}: tensor {UP3!r}")
    assert "is not in this shard" in msg


def test_tensor_missing_from_the_index(sharded_copy):
    edit_json(sharded_copy / "model.safetensors.index.json", lambda d: d["weight_map"].pop(UP3))
    assert f"tensor {UP3!r} is not in model.safetensors.index.json" in weight_error(sharded_copy)


def test_tensor_in_two_shards(sharded_copy):
    edit_tensors(
        sharded_copy / "model-00001-of-00002.safetensors",
        lambda t: t.update({UP3: np.zeros((128, 64), np.float32)}),
    )
    assert f"tensor {UP3!r} is also in model-00001" in weight_error(sharded_copy)


def _drop_lm_head(path):
    edit_tensors(path / "model.safetensors", lambda t: t.pop("lm_head.weight"))


@pytest.mark.parametrize(
    "where", [("tie_word_embeddings",), ("text_config", "tie_word_embeddings")], ids=["top", "text"]
)
def test_tied_checkpoint_without_lm_head_loads(ckpt_copy, where):
    _drop_lm_head(ckpt_copy)
    edit_json(ckpt_copy / "config.json", lambda d: d.pop("tie_word_embeddings"))
    edit_json(ckpt_copy / "config.json", _set(*where, value=True))
    ckpt = load_checkpoint(ckpt_copy)
    assert ckpt.tied_embeddings and "lm_head.weight" not in ckpt.tensors


def test_untied_checkpoint_without_lm_head_is_refused(ckpt_copy):
    _drop_lm_head(ckpt_copy)
    msg = weight_error(ckpt_copy)
    assert "'lm_head.weight' is missing (config.json has tie_word_embeddings false)" in msg


def test_contradictory_tie_is_refused(ckpt_copy):
    edit_json(ckpt_copy / "config.json", _set("text_config", "tie_word_embeddings", value=True))
    assert "expected them to agree" in weight_error(ckpt_copy)


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda d: d["text_config"].pop("head_dim"), "text_config.head_dim = None"),
        (_set("text_config", "num_key_value_heads", value=3), "divisor of num_attention_heads"),
        (_set("vision_config", "out_hidden_size", value=32), "out_hidden_size = 32"),
        (_set("vision_config", "deepstack_visual_indexes", value=[0, 7]), "deepstack"),
        (_set("vision_config", "in_channels", value=0), "in_channels = 0"),
    ],
    ids=["head_dim", "kv-heads", "out_hidden", "deepstack", "in_channels"],
)
def test_shape_keys_of_config(ckpt_copy, edit, needle):
    edit_json(ckpt_copy / "config.json", edit)
    msg = weight_error(ckpt_copy)
    assert "config.json" in msg and needle in msg


def test_shapes_follow_config(ckpt_copy):
    """A config that disagrees with the weights (one vision block more) names the tensor."""
    edit_json(ckpt_copy / "config.json", _set("vision_config", "depth", value=4))
    assert "'model.visual.blocks.3.norm1.weight' is missing" in weight_error(ckpt_copy)


# -- the CLIs: one line naming the shard and the tensor, exit 2 --------------------------------

SHARD_DAMAGE = {
    "truncated": (
        lambda d: truncate(d / "model-00002-of-00002.safetensors", 100),
        "model-00002-of-00002.safetensors: tensor 'model.language_model.",
    ),
    "corrupt-header": (
        lambda d: edit_header(
            d / "model-00002-of-00002.safetensors", lambda h: h[UP3].update(dtype="F17")
        ),
        f"model-00002-of-00002.safetensors: tensor {UP3!r} has dtype 'F17'",
    ),
    "missing-tensor": (
        lambda d: [
            edit_tensors(d / "model-00002-of-00002.safetensors", lambda t: t.pop(UP3)),
            edit_json(d / "model.safetensors.index.json", lambda i: i["weight_map"].pop(UP3)),
        ],
        f"model.safetensors.index.json: tensor {UP3!r} is missing",
    ),
    "wrong-shape": (
        lambda d: edit_tensors(
            d / "model-00002-of-00002.safetensors",
            lambda t: t.update({UP3: np.zeros((64, 64), np.float32)}),
        ),
        f"model-00002-of-00002.safetensors: tensor {UP3!r} has shape [64, 64]",
    ),
    "missing-shard": (
        lambda d: (d / "model-00001-of-00002.safetensors").unlink(),
        "model-00001-of-00002.safetensors: shard is missing but model.safetensors.index.json "
        "puts tensor 'model.visual.",
    ),
}


def one_error_line(rc, capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.mark.parametrize("kind", SHARD_DAMAGE)
def test_export_cli_refuses_a_bad_shard(sharded_copy, tmp_path, capsys, kind):
    from memvln_export import cli

    damage, needle = SHARD_DAMAGE[kind]
    damage(sharded_copy)
    out = tmp_path / "bundle"
    rc = cli.main(["--ckpt", str(sharded_copy), "--out", str(out), "--int8"])
    assert needle in one_error_line(rc, capsys)
    assert not out.exists()


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    import cv2

    path = tmp_path_factory.mktemp("video") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (64, 48))
    for _ in range(3):
        writer.write(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    return path


@pytest.mark.parametrize("kind", SHARD_DAMAGE)
def test_run_reference_cli_refuses_a_bad_shard(sharded_copy, video, capsys, kind):
    """Refused before transformers opens a shard (it would initialise a missing tensor with
    random weights and print a torch traceback for a wrong shape)."""
    from memvln_edge import cli

    damage, needle = SHARD_DAMAGE[kind]
    damage(sharded_copy)
    argv = ["run", "--reference", str(sharded_copy), "--video", str(video), "--instruction", "go"]
    assert needle in one_error_line(cli.main(argv), capsys)


@pytest.mark.parametrize(
    "field, value",
    [
        ("image_std", [[0.5], [0.5], [0.5]]),  # found by the fuzz harness: a TypeError traceback
        ("image_std", 0.5),
        ("image_mean", ["a", "b", "c"]),
        ("image_std", [0.5, 0.5, float("nan")]),
        ("image_std", [0.5, 0.5, True]),
    ],
)
def test_bad_preprocessor_normalisation_is_one_checkpoint_error(tiny_ckpt, tmp_path, field, value):
    ck = tmp_path / "ck"
    shutil.copytree(tiny_ckpt, ck)
    pre = ck / "preprocessor_config.json"
    data = json.loads(pre.read_text()) if pre.exists() else {}
    data[field] = value
    pre.write_text(json.dumps(data))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ck)
    assert "image_mean/image_std" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["preprocessor_config.json", "memvln.json", "config.json"])
def test_checkpoint_json_that_is_not_an_object_is_one_error(tiny_ckpt, tmp_path, name):
    ck = tmp_path / "ck"
    shutil.copytree(tiny_ckpt, ck)
    (ck / name).write_text("[1, 2, 3]")  # found by the fuzz harness (preprocessor_config.json)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ck)
    assert name in str(err.value) and "expected a JSON object" in str(err.value)
