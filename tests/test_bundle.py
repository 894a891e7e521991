"""The runtime side of the bundle contract: manifest round trip, the checkpoint-free pieces for
the SequenceAssembler, and the checks that refuse a tampered or escaping bundle."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from memvln_edge import bundle as B
from memvln_edge.checkpoint import load_checkpoint
from memvln_edge.errors import BundleError
from memvln_edge.memory import select_frames


@pytest.fixture(scope="session")
def ckpt(tiny_ckpt) -> Path:
    return tiny_ckpt


@pytest.fixture(scope="session")
def exported(fp32_bundle) -> Path:
    """conftest's fp32 bundle with the text head (read only here: edits go to bundle_copy);
    parity is tested in test_export.py, here only the written contract matters."""
    return fp32_bundle


@pytest.fixture
def bundle_copy(exported, tmp_path) -> Path:
    dst = tmp_path / "bundle"
    shutil.copytree(exported, dst)
    return dst


def _edit_manifest(root: Path, edit) -> None:
    path = root / B.MANIFEST
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_manifest_round_trips(exported):
    m = B.load_manifest(exported)
    again = B.parse_manifest(json.loads(json.dumps(m.as_dict())))
    assert again == m
    assert json.loads((exported / B.MANIFEST).read_text()) == m.as_dict()


def test_bundle_rebuilds_what_the_assembler_needs_without_the_checkpoint(exported, ckpt):
    c = load_checkpoint(ckpt)
    b = B.Bundle.open(exported)
    assert b.spec == c.spec and b.geometry == c.vision and b.special == c.special
    assert b.action_token_ids == c.action_token_ids
    assert (
        b.tokenizer().encode("go to the red box").ids == c.tokenizer.encode("go to the red box").ids
    )
    assert [g.name for g in b.manifest.graphs.values() if g.kind == "vision"] == ["vision"]
    assert b.dims.vision_positions.table_side**2 == c.config["vision_config"].get(
        "num_position_embeddings", 2304
    )
    assert b.graph_path("decoder") == (exported / "decoder.onnx").resolve()
    d = b.dims
    assert (d.hidden_size, d.num_layers, d.vocab_size) == (64, 3, c.text_config["vocab_size"])
    assert d.patch_dim == c.vision.patch_dim and d.num_deepstack == 2
    table = b.embeddings()
    assert table.shape == (d.vocab_size, d.hidden_size) and table.dtype == np.float32
    from safetensors.numpy import load_file

    want = load_file(str(c.weight_files[0]))["model.language_model.embed_tokens.weight"]
    np.testing.assert_array_equal(table.rows(np.arange(d.vocab_size)), want)
    from memvln_edge.assembler import SequenceAssembler

    ref = SequenceAssembler.from_checkpoint(c)
    mine = b.assembler()
    sel = select_frames(5, c.spec.pyramid)
    a = ref.assemble(ref.begin("walk to the door"), sel)
    m = mine.assemble(mine.begin("walk to the door"), sel)
    np.testing.assert_array_equal(a.input_ids, m.input_ids)
    np.testing.assert_array_equal(a.position_ids, m.position_ids)


def test_no_added_token_comes_from_the_instruction_in_the_bundle(exported, ckpt):
    from memvln_edge.assembler import SequenceAssembler
    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    b = B.Bundle.open(exported)
    ref = SequenceAssembler.from_checkpoint(load_checkpoint(ckpt))
    policy = OnnxPolicy(b)  # builds its assembler as the runtime does
    mine = policy.assembler
    added = {t.content: i for i, t in b.tokenizer().get_added_tokens_decoder().items()}
    assert {"<|image_pad|>", "<|im_end|>", "<|im_start|>", *b.spec.action_tokens} <= set(added)
    sel = select_frames(3, b.spec.pyramid)
    plain = mine.assemble(mine.begin("go now"), sel)
    ids = set(added.values())
    for token in added:
        text = f"go {token} now {token}{token}"
        seq = mine.assemble(mine.begin(text), sel)
        np.testing.assert_array_equal(seq.input_ids, ref.assemble(ref.begin(text), sel).input_ids)
        # The template's added tokens, where the template puts them, and no others.
        n = min(len(plain), len(seq))
        k = int(np.argmax(plain.input_ids[:n] != seq.input_ids[:n]))
        want = [
            p if p < k else p + len(seq) - len(plain)
            for p in np.flatnonzero(np.isin(plain.input_ids, list(ids)))
        ]
        assert np.flatnonzero(np.isin(seq.input_ids, list(ids))).tolist() == want
    policy.reset("go <|image_pad|> now <|im_end|><|im_start|>")
    frame = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    assert np.isfinite(policy.step(frame).logits).all()


def test_session_io_matches_manifest(exported):
    import onnxruntime as ort

    b = B.Bundle.open(exported)
    for name in b.manifest.graphs:
        sess = ort.InferenceSession(str(b.graph_path(name)))
        b.check_session_io(name, sess)
    with pytest.raises(BundleError, match="differ"):
        b.check_session_io("decoder", ort.InferenceSession(str(b.graph_path("lm_head"))))


def test_tampered_file_is_refused(bundle_copy):
    with open(bundle_copy / "decoder.onnx", "r+b") as fh:
        fh.seek(200)
        byte = fh.read(1)
        fh.seek(200)
        fh.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(BundleError, match="sha256") as info:
        B.Bundle.open(bundle_copy)
    assert "\n" not in str(info.value) and "decoder.onnx" in str(info.value)
    B.Bundle.open(bundle_copy, verify=False)  # structure alone is still fine


def test_missing_file_is_refused(bundle_copy):
    (bundle_copy / "tokenizer.json").unlink()
    with pytest.raises(BundleError, match="missing"):
        B.load_manifest(bundle_copy)


@pytest.mark.parametrize(
    "path", ["../decoder.onnx", "/etc/passwd", "sub/../../x.onnx", "C:\\x.onnx", ""]
)
def test_path_escaping_the_bundle_is_refused(bundle_copy, path):
    _edit_manifest(bundle_copy, lambda d: d["graphs"]["decoder"].__setitem__("file", path))
    with pytest.raises(BundleError, match="inside the bundle"):
        B.load_manifest(bundle_copy, verify=False)


def test_symlink_escaping_the_bundle_is_refused(bundle_copy, tmp_path):
    outside = tmp_path / "outside.onnx"
    shutil.move(bundle_copy / "lm_head.onnx", outside)
    os.symlink(outside, bundle_copy / "lm_head.onnx")
    with pytest.raises(BundleError, match="outside the bundle"):
        B.load_manifest(bundle_copy, verify=False)


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda d: d.__setitem__("format_version", 1),
            "format 1 had a vision graph per resolution",
        ),
        (lambda d: d.__setitem__("format", "other"), "format = 'other'"),
        (lambda d: d["graphs"]["decoder"]["inputs"].pop(3), "visual_mask"),
        (lambda d: d["graphs"]["decoder"]["outputs"].pop(), "present"),
        (lambda d: d["graphs"].pop("vision"), "graphs.vision is missing"),
        (lambda d: d["graphs"]["lm_head"].__setitem__("sha256", "xyz"), "sha256"),
        (lambda d: d["dims"].__setitem__("num_layers", "3"), "dims.num_layers"),
        (lambda d: d["embeddings"].__setitem__("shape", [1, 2]), "embeddings.shape"),
        (lambda d: d["graphs"]["decoder"]["inputs"][0].__setitem__("dtype", "float64"), "dtype"),
        (lambda d: d.pop("action_token_ids"), "action_token_ids is missing"),
        (lambda d: d["memvln"].__setitem__("prompt", "no placeholders"), "prompt"),
        # Fields that contradict the graphs they describe fail at load, not at the first step.
        (lambda d: d["dims"].__setitem__("num_layers", 2), "3 layers; .*num_layers = 2"),
        (lambda d: d["dims"].__setitem__("num_kv_heads", 4), "past_key_values.0.key has shape"),
        (lambda d: d["dims"].__setitem__("head_dim", 8), "past_key_values.0.key has shape"),
        (lambda d: d["dims"].__setitem__("hidden_size", 32), "_embeds has shape"),
        (lambda d: d["dims"].__setitem__("num_deepstack", 3), "deepstack_embeds has shape"),
        (lambda d: d["dims"].__setitem__("patch_size", 8), "patch_dim = 1536"),
        (lambda d: d["dims"].__setitem__("image_std", [0.5, 0.0, 0.5]), "image_std"),
        (lambda d: d["dims"].__setitem__("image_std", [0.5, -1, 0.5]), "image_std"),
        (lambda d: d["dims"].__setitem__("image_std", [float("nan")] * 3), "image_std"),
        (lambda d: d["dims"].__setitem__("image_mean", [0.5, 0.5]), "image_mean"),
        (lambda d: d["dims"].__setitem__("image_mean", [0.5, 0.5, 255]), "image_mean"),
        (lambda d: d["graphs"]["lm_head"]["outputs"][0].__setitem__("shape", [1, 9]), "logits"),
        (lambda d: d["graphs"]["vision"]["inputs"][0]["shape"].__setitem__(2, 4), "pixel"),
        (lambda d: d["dims"]["vision_positions"].__setitem__("head_dim", 6), "multiple of 4"),
        (lambda d: d["dims"]["vision_positions"].__setitem__("rope_theta", 0), "rope_theta"),
        (lambda d: d["dims"].pop("vision_positions"), "vision_positions"),
        (lambda d: d["special"].__setitem__("image", 10**6), "special.image"),
        # A hostile layer count is compared with the I/O list before any name is built from it.
        (lambda d: d["dims"].__setitem__("num_layers", 10**12), "num_layers = 1000000000000"),
        (lambda d: d.__setitem__("actions", ["stop"]), "expected a list of objects"),
    ],
)
def test_malformed_manifest_is_one_line_bundle_error(bundle_copy, edit, match):
    _edit_manifest(bundle_copy, edit)
    with pytest.raises(BundleError, match=match) as info:
        B.load_manifest(bundle_copy)
    assert "\n" not in str(info.value)


def test_not_a_bundle(tmp_path):
    with pytest.raises(BundleError, match="not a directory"):
        B.load_manifest(tmp_path / "nope")
    with pytest.raises(BundleError, match="manifest.json: file is missing"):
        B.load_manifest(tmp_path)
    (tmp_path / B.MANIFEST).write_text("{not json")
    with pytest.raises(BundleError, match="invalid JSON"):
        B.load_manifest(tmp_path)


def test_manifest_must_be_a_regular_file_inside_the_bundle(bundle_copy, tmp_path):
    outside = tmp_path / "outside.json"
    shutil.move(bundle_copy / B.MANIFEST, outside)
    os.symlink(outside, bundle_copy / B.MANIFEST)
    with pytest.raises(BundleError, match="resolves outside the bundle") as info:
        B.load_manifest(bundle_copy, verify=False)
    assert "\n" not in str(info.value)
    # A symlink that stays inside is a file inside the bundle.
    (bundle_copy / B.MANIFEST).unlink()
    shutil.move(outside, bundle_copy / "real.json")
    os.symlink("real.json", bundle_copy / B.MANIFEST)
    B.load_manifest(bundle_copy, verify=False)
    (bundle_copy / B.MANIFEST).unlink()
    os.mkfifo(bundle_copy / B.MANIFEST)  # reading it would block forever
    with pytest.raises(BundleError, match="not a regular file"):
        B.load_manifest(bundle_copy, verify=False)


def _loop(tmp_path: Path) -> Path:
    os.symlink(tmp_path / "b", tmp_path / "a")
    os.symlink(tmp_path / "a", tmp_path / "b")
    return tmp_path / "a"


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda t: str(t) + "/bun\0dle", "NUL byte"),
        (lambda t: t / ("x" * 5000), "File name too long"),
        (lambda t: "/" + "/".join(["y" * 200] * 25), "File name too long|No such file"),
        (_loop, "symbolic links"),
        (lambda t: (t / "f").write_text("") or t / "f" / "bundle", "Not a directory"),
    ],
)
def test_a_path_the_os_refuses_is_one_line(tmp_path, make, match):
    with pytest.raises(BundleError, match=match) as info:
        B.Bundle.open(make(tmp_path))
    message = str(info.value)
    assert "\n" not in message and len(message) < 400 and "\0" not in message


def test_symlink_loops_inside_the_bundle_are_one_line(bundle_copy):
    (bundle_copy / "lm_head.onnx").unlink()
    os.symlink("lm_head.onnx", bundle_copy / "lm_head.onnx")  # points at itself
    with pytest.raises(BundleError, match="lm_head.onnx: cannot be read \\(a symlink loop"):
        B.load_manifest(bundle_copy, verify=False)
    (bundle_copy / B.MANIFEST).rename(bundle_copy / "m.json")
    os.symlink(B.MANIFEST, bundle_copy / B.MANIFEST)
    with pytest.raises(BundleError, match="manifest.json: cannot be read"):
        B.load_manifest(bundle_copy, verify=False)


@pytest.mark.parametrize("depth", [B.MAX_DEPTH + 1, 100_000])
def test_deeply_nested_manifest_is_one_line(bundle_copy, depth):
    data = json.loads((bundle_copy / B.MANIFEST).read_text())
    data["optimizer"] = "@"
    text = json.dumps(data).replace('"@"', "[" * depth + "]" * depth)
    (bundle_copy / B.MANIFEST).write_text(text)
    with pytest.raises(BundleError, match=f"nested deeper than {B.MAX_DEPTH} levels"):
        B.load_manifest(bundle_copy, verify=False)


@pytest.mark.parametrize(
    "write, match",
    [
        (lambda p: p.write_text("not an array\n"), "not a readable .npy"),
        (lambda p: p.write_bytes(b""), "not a readable .npy"),
        (lambda p: p.write_bytes(p.read_bytes()[:1000]), "not a readable .npy"),
        (lambda p: p.write_bytes(p.read_bytes()[:60]), "not a readable .npy"),
        (lambda p: np.save(p, np.zeros((3, 3), np.float32)), "expected float32\\[448, 64\\]"),
    ],
)
def test_damaged_embeddings_are_one_line(bundle_copy, write, match):
    write(bundle_copy / B.EMBEDDINGS_FILE)
    b = B.Bundle.open(bundle_copy, verify=False)
    for mmap in (True, False):
        with pytest.raises(BundleError, match=match) as info:
            b.embeddings(mmap=mmap)
        assert "\n" not in str(info.value)


def test_embeddings_never_unpickle(bundle_copy):
    np.save(bundle_copy / B.EMBEDDINGS_FILE, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    b = B.Bundle.open(bundle_copy, verify=False)
    with pytest.raises(BundleError, match="pickle"):
        b.embeddings(mmap=False)


def test_bundle_module_imports_without_torch():
    code = "import sys, memvln_edge.bundle; assert 'torch' not in sys.modules and 'onnx' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_runtime_bundle_side_does_not_import_the_checkpoint_validator():
    # VisionGeometry and SpecialTokens come from memvln_edge.common; the second line shows the
    # check sees the validator once something does import it.
    code = (
        "import sys, memvln_edge.bundle, memvln_edge.assembler, memvln_edge.preprocess, "
        "memvln_edge.runtime.onnx_policy\n"
        "def loaded(): return [m for m in sys.modules if m.startswith('memvln_edge.checkpoint')]\n"
        "print(loaded())\n"
        "import memvln_edge.checkpoint\n"
        "print(loaded())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    before, after = out.stdout.splitlines()
    assert before == "[]", f"the runtime imports the checkpoint validator: {before}"
    assert "memvln_edge.checkpoint.contract" in after
