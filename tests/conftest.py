"""Shared fixtures: tiny checkpoints made here (never downloaded), frames from a seeded RNG."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")


@pytest.fixture(scope="session", autouse=True)
def trace_cache(tmp_path_factory):
    """Every export in the suite (subprocesses too) shares one MEMVLN_TRACE_CACHE: a part that
    an earlier export traced (the same module, weights and I/O) is copied, not traced again.
    tests/test_trace_cache.py checks that a copy is byte for byte what tracing writes."""
    from memvln_export.trace import TRACE_CACHE_ENV

    before = os.environ.get(TRACE_CACHE_ENV)
    os.environ[TRACE_CACHE_ENV] = str(tmp_path_factory.mktemp("trace-cache"))
    yield
    if before is None:
        os.environ.pop(TRACE_CACHE_ENV, None)
    else:
        os.environ[TRACE_CACHE_ENV] = before


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """A random 'tiny' MemVLN checkpoint (seed 0), built once per session."""
    from memvln_export.tiny import make_checkpoint

    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny", "tiny", seed=0)


@pytest.fixture(scope="session")
def fp32_bundle(tiny_ckpt, tmp_path_factory):
    """The tiny checkpoint exported in fp32 with the text head, once per session."""
    from memvln_export.cli import main

    out = tmp_path_factory.mktemp("bundles") / "tiny-fp32"
    assert main(["--ckpt", str(tiny_ckpt), "--out", str(out), "--fp32", "--text-head"]) == 0
    return out


@pytest.fixture(scope="session")
def fused_last_bundle(tiny_ckpt, tmp_path_factory):
    """The tiny checkpoint in fp32 with --last-layer-attention fused, once per session."""
    from memvln_export.cli import main

    out = tmp_path_factory.mktemp("bundles") / "tiny-fp32-fused-last"
    argv = ["--ckpt", str(tiny_ckpt), "--out", str(out), "--fp32"]
    assert main([*argv, "--last-layer-attention", "fused", "--quiet"]) == 0
    return out


@pytest.fixture(scope="session")
def eager_last_bundle(tiny_ckpt, tmp_path_factory):
    """The tiny checkpoint in fp32 with --last-layer-attention eager (the form of bundles made
    before in-place became the default), once per session."""
    from memvln_export.cli import main

    out = tmp_path_factory.mktemp("bundles") / "tiny-fp32-eager-last"
    argv = ["--ckpt", str(tiny_ckpt), "--out", str(out), "--fp32"]
    assert main([*argv, "--last-layer-attention", "eager", "--quiet"]) == 0
    return out


@pytest.fixture
def frames():
    """A deterministic list of 12 random RGB frames of a non-square camera size."""
    rng = np.random.default_rng(1234)
    return [rng.integers(0, 256, (90, 120, 3), dtype=np.uint8) for _ in range(12)]
