"""A PolicySpec and a device profile -> a policy: the one place a profile becomes a policy.

`memvln-edge run`, `serve`, `ros2`, `eval` / `profile` and the tools build their policies here
(``make_policy``; bundles through ``onnx_policy``), so the profile's sessions (providers, threads,
graph optimisation, ``strict``), IO binding, prefill chunking, reuse and ``[pyramid]`` reach each
of them alike. The pyramid override is merged before the policy is built, so every onnxruntime
session opens once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from memvln_edge.bundle import Bundle
from memvln_edge.defaults import default_bundle
from memvln_edge.errors import Field, SettingError
from memvln_edge.policy_spec import PolicySpec
from memvln_edge.profiles import DeviceProfile
from memvln_edge.runtime import memplan
from memvln_edge.runtime.info import available_mb, profile_pyramid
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


def make_policy(spec: PolicySpec, profile: DeviceProfile, sessions: int = 1) -> Any:
    """The policy ``spec`` names, run with ``profile``: a RemotePolicy over ``spec.remote``, a
    ReferencePolicy, or the bundle's (the
    embedded default bundle when none is named) OnnxPolicy, whose memory plan counts
    ``sessions`` episodes' KV (a server's max_sessions). Blocks while the model loads; raises
    MemVLNError (one line) for a bad combination with the profile, a bundle that does not fit or
    an unreachable server's credentials."""
    if spec.remote.server is not None:
        from memvln_edge.serve.client import remote_policy  # grpc only when it runs

        return remote_policy(spec.remote, profile)
    if spec.reference is not None:
        from memvln_edge.reference import ReferencePolicy  # torch: never on the runtime path

        return ReferencePolicy(
            spec.reference,
            dtype=spec.dtype,
            quantisation=spec.quantisation,
            text_action=spec.text_action,
        )
    profile = spec.reuse.over(profile)
    bundle = spec.bundle if spec.bundle is not None else default_bundle()
    check_memory(bundle, profile, sessions)  # before any session loads a weight
    return onnx_policy(bundle, profile, strict=spec.strict_provider, reuse=not spec.reuse.recompute)


def check_memory(bundle: Any, profile: Any, sessions: int = 1) -> None:
    """Refuse a bundle whose memory plan on the profile's pyramid, with `sessions` episodes' KV
    cache resident at once, exceeds the profile's memory_mb (or, without one, this host's
    available memory): a SettingError naming the bundle and profile fields."""
    b = Bundle.open(bundle, verify=False)
    plan = memplan.plan(
        memplan.bundle_shapes(b),
        memplan.bundle_weights_mb(b),
        0.0,
        profile_pyramid(b.spec.pyramid, profile),
        profile.decoder_chunk or 0,
    )
    kv = plan["kv_cache_mb"] * sessions
    total = plan["total_mb"] + kv - plan["kv_cache_mb"]
    avail = available_mb(profile)
    if avail is not None and total > avail:
        where = ("{} {}'s memory_mb", Field("profile"), profile.name)
        if not profile.memory_mb:
            where = ("available memory",)
        sessions_kv = f" for {sessions} sessions" if sessions > 1 else ""
        raise SettingError(
            f"{{}} {{}}: its memory plan is {total:,.0f} MiB (weights {plan['weights_mb']:,.0f}, "
            f"KV {kv:,.0f}{sessions_kv}, activations and arena "
            f"{plan['activations_mb'] + plan['arena_mb']:,.0f}) and the {where[0]} is "
            f"{avail:,.0f} MiB; expected a smaller precision or pyramid (memvln-edge info shows "
            "the plan)",
            Field("bundle"),
            bundle,
            *where[1:],
        )
