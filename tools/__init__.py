"""Developer tools: benchmarks, the tiny-checkpoint maker, the MiniWorld trainer.

Not installed with the distribution; run from the repository root as `python -m tools.NAME`.
"""
