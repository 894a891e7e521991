"""Env specs and seed lists: the ``"miniworld:FAMILY"`` and ``"0-9,20"`` strings the CLIs and
tools take."""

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


def parse_seeds(text: str) -> list[int]:
    """'0-49' or '0,3,7' or '0-9,20-29' -> sorted unique seeds; raises MemVLNError."""
    seeds: set[int] = set()
    try:
        for part in str(text).split(","):
            lo, sep, hi = part.strip().partition("-")
            seeds.update(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise MemVLNError(f"seeds {text!r}: not valid; expected e.g. 0-49 or 0,3,7") from None
    if not seeds:
        raise MemVLNError(f"seeds {text!r}: selects no seeds; expected e.g. 0-49")
    return sorted(seeds)
