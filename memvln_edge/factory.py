"""A device profile and a bundle -> an OnnxPolicy: the one place a profile becomes a policy.

`memvln-edge run`, `serve`, `eval` / `profile` and the tools build their bundle policies here, so
the profile's sessions (providers, threads, graph optimisation, ``strict``), IO binding, prefill
chunking, reuse and ``[pyramid]`` reach each of them alike. The pyramid override is merged before
the policy is built, so every onnxruntime session opens once.
"""

from __future__ import annotations

from pathlib import Path

from memvln_edge.bundle import Bundle
from memvln_edge.profiles import DeviceProfile
from memvln_edge.runtime.info import profile_pyramid
from memvln_edge.runtime.onnx_policy import OnnxPolicy
from memvln_edge.runtime.sessions import SessionConfig


def session_config(profile: DeviceProfile, strict: bool = False) -> SessionConfig:
    """The profile's onnxruntime settings; ``strict`` refuses a provider this build lacks."""
    return SessionConfig(
        providers=tuple(profile.providers),
        intra_op_threads=profile.threads.intra_op,
        inter_op_threads=profile.threads.inter_op,
        graph_optimization=profile.graph_optimization,
        strict=strict,
    )


def onnx_policy(
    bundle: str | Path | Bundle, profile: DeviceProfile, strict: bool = False, reuse: bool = True
) -> OnnxPolicy:
    """The policy ``profile`` runs ``bundle`` with: its sessions, IO binding, ``decoder_chunk``,
    ``reuse`` / ``refresh`` and its ``[pyramid]`` over the bundle's. ``reuse=False`` recomputes
    every step. Blocks while the sessions load; raises BundleError for a bad bundle, MemVLNError
    (``strict``) for a missing provider."""
    b = bundle if isinstance(bundle, Bundle) else Bundle.open(bundle)
    approximate = profile.reuse == "approximate"
    return OnnxPolicy(
        b,
        session=session_config(profile, strict),
        reuse=reuse,
        pyramid=profile_pyramid(b.spec.pyramid, profile),
        io_binding=profile.io_binding or None,
        decoder_chunk=profile.decoder_chunk,
        reuse_mode=profile.reuse,
        refresh=profile.refresh if approximate else None,
    )
