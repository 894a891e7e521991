"""The models an evaluation runs, from their JSON-able specs: what `memvln-edge eval` and
`profile` build their entries from, and what a Ray worker (``memvln_edge.evaluation.worker``)
rebuilds them from. Raises MemVLNError (one line) for a bad path or setting."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from memvln_edge.bundle import MANIFEST, load_manifest
from memvln_edge.common import sha256_file
from memvln_edge.errors import MemVLNError
from memvln_edge.evaluation.records import ModelEntry
from memvln_edge.factory import onnx_policy
from memvln_edge.policy_spec import ReuseConfig
from memvln_edge.profiles import DeviceProfile, load_profile


def _require_dir(path: str, flag: str, what: str) -> Path:
    p = Path(path)
    if not p.is_dir():
        raise MemVLNError(f"{flag} {path}: not a directory; expected {what}")
    return p


def directory_size(path: str | Path) -> int:
    """Bytes on disk of a bundle: the sum of the sizes of every file under it."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def reference_entry(
    path: str, flag: str, dtype: str, label: str, cache: dict, threads: int = 0
) -> tuple[ModelEntry, tuple[str, ...]]:
    """A ModelEntry for a checkpoint, and its action tokens; policies of the same (checkpoint,
    dtype) share weights through ``cache``. ``threads`` > 0 sets torch's intra-op threads (for
    the whole process) when the policy is built; 0 keeps torch's default."""
    from memvln_edge.checkpoint import load_checkpoint  # the reference side only

    root = _require_dir(path, flag, "a MemVLN checkpoint directory")
    ckpt = load_checkpoint(root)
    key = (str(root.resolve()), dtype)

    def factory():
        from memvln_edge.reference import ReferencePolicy  # torch, only when a reference runs

        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        policy = ReferencePolicy(ckpt, dtype=dtype, model=cache.get(key))
        cache[key] = policy.model
        return policy

    entry = ModelEntry(
        label,
        "reference",
        {"checkpoint": ckpt.digest(), "dtype": dtype},
        factory,
        str(root),
        {"precision": dtype},
    )
    return entry, tuple(ckpt.spec.action_tokens)


def bundle_entry(
    path: str, label: str, profile: DeviceProfile, strict: bool = False
) -> tuple[ModelEntry, tuple[str, ...]]:
    """A ModelEntry for a bundle run with ``profile`` (memvln_edge.factory), and its action
    tokens; ``strict`` refuses a provider the onnxruntime build lacks. The profile's ``[pyramid]``
    is not applied: the bundle keeps its own, the reference's, so the comparison is like for like.
    """
    profile = dataclasses.replace(profile, pyramid=None)
    root = _require_dir(path, "--bundle", "an exported bundle directory")
    manifest = load_manifest(root, verify=False)
    info = {"precision": manifest.precision, "bundle_size_bytes": directory_size(root)}
    identity: dict[str, Any] = {"manifest": sha256_file(root / MANIFEST)}
    if profile.decoder_chunk:  # chunked int8 logits differ in the last bits: not the same run
        identity["decoder_chunk"] = profile.decoder_chunk
    if profile.reuse == "approximate":  # other logits: not the same run either
        identity["reuse"] = {"mode": profile.reuse, "refresh": profile.refresh}
    entry = ModelEntry(
        label, "bundle", identity, lambda: onnx_policy(root, profile, strict), str(root), info
    )
    return entry, tuple(manifest.spec.action_tokens)


def bundle_profile(spec: dict[str, Any], threads: int = 0) -> DeviceProfile:
    """The profile a bundle spec runs with: its --profile with --reuse/--refresh over it, and
    its intra-op threads: the spec's ``threads`` (--threads) if set, else ``threads`` (a Ray
    worker's CPUs) where the profile leaves them to onnxruntime (0 = every core of the node,
    which several workers on one node would share)."""
    reuse = ReuseConfig(mode=spec.get("reuse"), refresh=spec.get("refresh"))
    profile = reuse.over(load_profile(spec["profile"]))
    if spec.get("threads"):
        threads = spec["threads"]
    elif profile.threads.intra_op != 0:
        threads = 0
    if threads > 0:
        profile = dataclasses.replace(
            profile, threads=dataclasses.replace(profile.threads, intra_op=threads)
        )
    return profile


def entry_from_spec(
    spec: dict[str, Any], cache: dict, threads: int = 0
) -> tuple[ModelEntry, tuple[str, ...]]:
    """A ModelEntry (and its action tokens) from its JSON-able spec: what the CLI builds its
    entries from and what a Ray worker rebuilds them from, with ``threads`` (the worker's CPUs)
    where the spec sets none. Raises MemVLNError (one line)."""
    if spec["kind"] == "reference":
        entry, tokens = reference_entry(
            spec["path"],
            spec["flag"],
            spec["dtype"],
            spec["label"],
            cache,
            spec.get("threads") or threads,
        )
    else:
        profile = bundle_profile(spec, threads)
        entry, tokens = bundle_entry(spec["path"], spec["label"], profile, spec["strict"])
    entry.spec = spec
    return entry, tokens
