"""Env specs: the ``"miniworld"`` / ``"miniworld:FAMILY"`` strings the CLIs and tools take."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from memvln_edge.errors import MemVLNError
from memvln_edge.sim.scenes import DEFAULT_FAMILY, list_families


@dataclass(frozen=True)
class EnvSpec:
    """A parsed ``"miniworld"`` / ``"miniworld:FAMILY"`` string."""

    env: str
    family: str


# The simulators a spec may name, with the families each accepts.
ENV_FAMILIES: dict[str, Callable[[], list[str]]] = {"miniworld": list_families}


def parse_env_spec(spec: str) -> EnvSpec:
    """Parse ``"miniworld"`` (the default family) or ``"miniworld:NAME"``.

    Raises MemVLNError naming the allowed envs or families.
    """
    env, _, family = str(spec).strip().partition(":")
    if env not in ENV_FAMILIES:
        raise MemVLNError(
            f"unknown env {env!r} in spec {spec!r}; expected one of {', '.join(ENV_FAMILIES)}"
        )
    family = family or DEFAULT_FAMILY
    allowed = ENV_FAMILIES[env]()
    if family not in allowed:
        raise MemVLNError(
            f"unknown {env} family {family!r} in spec {spec!r}; expected one of {', '.join(allowed)}"
        )
    return EnvSpec(env, family)
