"""The MemVLN checkpoint contract: a Hugging Face Qwen3-VL directory plus memvln.json.

Loading reads only JSON, the tokenizer (with the `tokenizers` library) and the safetensors
headers; it imports neither torch nor transformers and never unpickles. The headers are parsed
here with json + struct, before torch or the safetensors library sees a shard, and every tensor
Qwen3-VL's config.json implies is checked for presence, shape and layout in its file; tensor data
is never read. Every violation raises CheckpointError with one line naming the file, the field
(or tensor) and what was expected (docs/checkpoint.md lists them all).

contract.py holds the Checkpoint and load_checkpoint, shards.py the safetensors index and header
reader, qwen3vl.py the config.json checks and the Qwen3-VL tensor table, jsonfile.py the JSON
reader they share; VisionGeometry, SpecialTokens and the file digests live in memvln_edge.common,
which the runtime's bundle code imports without this package.
"""

from memvln_edge.checkpoint.contract import (
    DEFAULT_IMAGE_MEAN,
    DEFAULT_IMAGE_STD,
    TOKENIZER_FILES,
    Checkpoint,
    load_checkpoint,
)
from memvln_edge.checkpoint.qwen3vl import (
    DEFAULT_DEEPSTACK,
    DEFAULT_VISION_INTS,
    FLOAT_DTYPES,
    LM_HEAD,
    MODEL_TYPE,
    REQUIRED_INTS,
    TEXT_PREFIX,
    VISION_PREFIX,
    expected_tensors,
    tie_word_embeddings,
)
from memvln_edge.checkpoint.shards import (
    INDEX_FILE,
    MAX_SAFETENSORS_HEADER,
    SAFETENSORS_DTYPES,
    SINGLE_FILE,
    TensorInfo,
    read_safetensors_header,
)
from memvln_edge.common import SpecialTokens, VisionGeometry, digest_files, sha256_file

__all__ = [
    "DEFAULT_DEEPSTACK",
    "DEFAULT_IMAGE_MEAN",
    "DEFAULT_IMAGE_STD",
    "DEFAULT_VISION_INTS",
    "FLOAT_DTYPES",
    "INDEX_FILE",
    "LM_HEAD",
    "MAX_SAFETENSORS_HEADER",
    "MODEL_TYPE",
    "REQUIRED_INTS",
    "SAFETENSORS_DTYPES",
    "SINGLE_FILE",
    "TEXT_PREFIX",
    "TOKENIZER_FILES",
    "VISION_PREFIX",
    "Checkpoint",
    "SpecialTokens",
    "TensorInfo",
    "VisionGeometry",
    "digest_files",
    "expected_tensors",
    "load_checkpoint",
    "read_safetensors_header",
    "sha256_file",
    "tie_word_embeddings",
]
