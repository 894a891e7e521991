"""Evaluation and profiling: `memvln-edge eval` and `memvln-edge profile` (docs/evaluation.md).

- ``records``: settings, model entries and per-episode records (every other module reads them);
- ``store``: results.jsonl and config.json, so a run resumes;
- ``runner``: drive policies on an episode set (``run_models``);
- ``fidelity``: open-loop comparison on the reference's replayed trajectories;
- ``stats``: percentiles, paired bootstrap CIs, exact McNemar;
- ``report``: report.json (docs/report-schema.md), report.md, latency.png, sr.png;
- ``commands``: the argparse adders ``add_eval`` and ``add_profile``.

Importing this package imports none of its modules (nor torch, onnxruntime or matplotlib).
"""
