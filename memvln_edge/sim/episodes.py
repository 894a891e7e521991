"""Kept for memvln_edge.evaluation.episodes_runner's import; new code imports memvln_edge.sim
(or sim.scenes, sim.planner, sim.specs)."""

from memvln_edge.sim.specs import EnvSpec, parse_env_spec  # noqa: F401
