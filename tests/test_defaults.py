"""The README's main command: `memvln-edge run` with no model and no source exports the shipped
policy to the default int8 bundle (its parity gates must pass on this machine's CPU) and drives
MiniWorld; the cached bundle is keyed by the checkpoint's digest."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
if importlib.util.find_spec("miniworld") is None:  # not imported: pyglet must go headless first
    pytest.skip("MiniWorld is not installed (the `sim` extra)", allow_module_level=True)

from memvln_edge import bundle as B  # noqa: E402
from memvln_edge.checkpoint import load_checkpoint  # noqa: E402
from memvln_edge.defaults import SHIPPED_CHECKPOINT  # noqa: E402


def test_embedded_default_exports_a_passing_int8_bundle_and_runs(tmp_path):
    env = {**os.environ, "MEMVLN_EDGE_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "memvln_edge.cli", "run", "--max-steps", "3"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = [json.loads(line) for line in proc.stdout.strip().splitlines()]
    assert 1 <= len(records) <= 3 and [r["step"] for r in records] == list(range(len(records)))
    assert all(0 <= r["action_id"] <= 9 for r in records)
    digest = load_checkpoint(SHIPPED_CHECKPOINT).digest()
    (bundle,) = (tmp_path / "cache").iterdir()
    assert bundle.name == f"miniworld-policy-{digest[:12]}-int8"
    manifest = B.load_manifest(bundle)
    # The gates passed for real: the default export never forces.
    assert manifest.parity["passed"] is True and not manifest.parity.get("forced")
    assert manifest.source["digest"] == digest
