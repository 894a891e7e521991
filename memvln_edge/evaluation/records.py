"""What an evaluation is and what it produces: settings, models and per-episode records.

Every module of ``memvln_edge.evaluation`` reads these; this one imports none of them. Records
round-trip through JSON exactly (``to_json`` / ``from_json``), which is how ``results.jsonl``
keeps them (``memvln_edge.evaluation.store``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from memvln_edge.errors import Field, SettingError
from memvln_edge.metrics import VLNCE_MAX_STEPS
from memvln_edge.policy import Policy
from memvln_edge.sim import Episode, make_episodes, parse_env_spec

# Bumped when the layout of a results.jsonl line changes: old lines then no longer match.
RESULTS_VERSION = 1


@dataclass(frozen=True)
class EvalSettings:
    """What decides per-episode results (hashed), plus the episode set (not hashed).

    The episode set is ``make_episodes(family, range(seed, seed + episodes))``; it is left out of
    the hash because results are keyed per episode id, so a rerun with more episodes extends the
    same results instead of redoing them.
    """

    env: str = "miniworld"
    episodes: int = 10
    seed: int = 0
    max_steps: int = VLNCE_MAX_STEPS
    resolution: int = 128
    profile: str = "cpu"
    fast_action_frames: int = 3
    fast_action_repeats: int = 3

    # The integer settings, each with its least value.
    MINIMUMS = (
        ("episodes", 1),
        ("seed", 0),  # numpy and gymnasium seeds are non-negative
        ("max_steps", 1),
        ("resolution", 8),
        ("fast_action_frames", 0),
        ("fast_action_repeats", 1),
    )

    def validate(self) -> EvalSettings:
        """Raises MemVLNError (a SettingError naming the field and its value); returns self."""
        parse_env_spec(self.env)
        for name, low in self.MINIMUMS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise SettingError(
                    "{} {!r} is not valid; expected an integer >= {}", Field(name), value, low
                )
        return self

    @property
    def env_spec(self) -> str:
        spec = parse_env_spec(self.env)
        return f"{spec.env}:{spec.family}"

    def hashed(self) -> dict[str, Any]:
        return {
            "results_version": RESULTS_VERSION,
            "env": self.env_spec,
            "max_steps": self.max_steps,
            "resolution": self.resolution,
            "profile": self.profile,
        }

    def episode_set(self) -> list[Episode]:
        family = parse_env_spec(self.env).family
        return make_episodes(family, range(self.seed, self.seed + self.episodes))


@dataclass
class ModelEntry:
    """One model to evaluate; ``factory`` builds its policy only when something must run.

    ``identity`` is what makes its results its own (checkpoint digest and dtype, bundle manifest
    digest): it goes into the config hash. ``info`` is reported as is (precision, size on disk).
    ``spec`` is the JSON-able recipe the entry was built from (``models.entry_from_spec``): what
    a Ray worker rebuilds the same model from; None for an entry made in Python with a factory.
    """

    label: str
    kind: str  # "reference" or "bundle"
    identity: dict[str, Any]
    factory: Callable[[], Policy]
    path: str | None = None
    info: dict[str, Any] = field(default_factory=dict)
    spec: dict[str, Any] | None = None


@dataclass
class StepRecord:
    """One decision: what the policy returned and the low-level steps actually executed."""

    action_id: int
    logits: list[float] | None  # None when the step faulted
    latency_ms: dict[str, float]
    tokens_recomputed: int
    tokens_reused: int
    low_level: list[int]  # executed (the tail of the last decision is cut at max_steps)
    pose: tuple[float, float, float]  # (x, z, yaw_deg) where the decision was taken
    fault: bool = False


@dataclass
class EpisodeResult:
    """A closed-loop episode of one model; ``to_json`` / ``from_json`` round-trip exactly."""

    model: str
    policy: str
    episode_id: str
    seed: int
    metrics: dict[str, float]
    stop_called: bool
    steps: list[StepRecord]
    trajectory: list[tuple[float, float, float]]  # start pose, then after every low-level step
    distances: list[float]  # distance to the goal after every low-level step

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EpisodeResult:
        fields = dict(data)
        fields["steps"] = [StepRecord(**{**s, "pose": tuple(s["pose"])}) for s in data["steps"]]
        fields["trajectory"] = [tuple(p) for p in data["trajectory"]]
        return cls(**fields)


@dataclass
class EpisodeFidelity:
    """Per-episode sums (so episodes pool exactly) and the per-step KL values."""

    episode_id: str
    steps: int = 0  # decisions compared (reference decisions whose logits were recorded)
    agree: int = 0
    faults: int = 0  # steps where the compared policy raised PolicyFault (counted as STOP)
    kl: list[float] = field(default_factory=list)
    signal_energy: float = 0.0
    noise_energy: float = 0.0
    pose_error_max_m: float = 0.0  # replay drift from the reference's recorded poses

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EpisodeFidelity:
        return cls(**data)


@dataclass
class ModelRun:
    """Everything measured for one model (the report is computed from these)."""

    entry: ModelEntry
    policy_name: str
    episodes: list[EpisodeResult]
    fidelity: list[EpisodeFidelity] | None = None
    fast_action: dict[str, Any] | None = None
    peak_rss_bytes: int | None = None
    gpu_memory_bytes: int | None = None
    resumed_episodes: int = 0


@dataclass
class EvalRun:
    """A finished run; ``rss_note`` replaces the report's note on ``peak_rss_bytes`` when the
    figures come from elsewhere than this process (Ray workers)."""

    settings: EvalSettings
    episodes: list[Episode]
    reference: str | None
    models: dict[str, ModelRun] = field(default_factory=dict)
    rss_note: str | None = None
