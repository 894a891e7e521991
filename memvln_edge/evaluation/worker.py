"""One Ray worker's work, without Ray: the simulator and every model of a run, loaded once, then
whole episodes for every model at a time (``memvln_edge.evaluation.sharded`` makes an actor of
``EpisodeWorker`` and drives it; docs/evaluation.md, "Sharded over Ray").

    driver ── prepare() ──> check every file against the driver's digests, load env + models
           ── episode(task) ──> closed loop of each model still missing, in model order, then
                                each compared model's fidelity replay on the reference's run
           <── JSON text: the results lines' data, exactly what a serial run stores

One task is one episode for every model, so the pairs behind paired CIs and McNemar's test are
never split across workers. Every argument and every reply is JSON text: nothing of ours is
pickled (Ray's transport carries strings). Errors a user can cause (a file that differs on this
node, a bundle that will not load) come back as ``{"error": "node ...: ..."}``, one line; a bug
comes back with its traceback (``"traceback"``) for the driver to print.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import traceback
from pathlib import Path
from typing import Any

from memvln_edge.checkpoint import TOKENIZER_FILES, load_checkpoint, sha256_file
from memvln_edge.errors import MemVLNError
from memvln_edge.evaluation.fidelity import replay_episode
from memvln_edge.evaluation.records import EpisodeResult, EvalSettings
from memvln_edge.evaluation.runner import (
    _gpu_memory,
    measure_fast_action,
    peak_rss_bytes,
    run_policy_episode,
)
from memvln_edge.sim import make_env, make_episodes, parse_env_spec


def node_name() -> str:
    """This host's name and, inside Ray, the node's IP: how errors and logs name a node."""
    ray = sys.modules.get("ray")  # imported only where Ray started this process
    host = socket.gethostname()
    if ray is not None and ray.is_initialized():
        return f"{host} ({ray.util.get_node_ip_address()})"
    return host


def model_files(spec: dict[str, Any]) -> dict[str, str]:
    """sha256 of each file a model's identity rests on, by path relative to its directory.

    A checkpoint: the files ``Checkpoint.digest()`` covers (config, memvln.json, tokenizer,
    weights). A bundle: its manifest.json, which lists every other file's digest (checked when
    the bundle opens). Raises MemVLNError (one line) for a checkpoint that does not load.
    """
    root = Path(spec["path"])
    if spec["kind"] == "reference":
        ckpt = load_checkpoint(root)
        names = ["config.json", "memvln.json", *TOKENIZER_FILES]
        files = [root / n for n in names] + list(ckpt.weight_files)
    else:
        files = [root / "manifest.json"]
    return {str(f.relative_to(root)): sha256_file(f) for f in files}


def check_files(root: Path, expected: dict[str, str], node: str) -> None:
    """Raise MemVLNError naming the node and the first file that is missing or differs here."""
    for rel, digest in sorted(expected.items()):
        path = root / rel
        if not path.is_file():
            raise MemVLNError(
                f"node {node}: {path}: file is missing on this node; expected the driver's files "
                "on storage every node sees (the same path everywhere)"
            )
        here = sha256_file(path)
        if here != digest:
            raise MemVLNError(
                f"node {node}: {path}: sha256 {here[:12]}... here, {digest[:12]}... on the driver; "
                "expected the same file on every node (shared storage)"
            )


class EpisodeWorker:
    """Holds one env and every model of a run; runs whole episodes (see the module docstring).

    ``settings`` is ``EvalSettings`` as JSON; ``models`` a JSON list, in model order, of
    ``{"spec": ..., "identity": ..., "files": ...}`` (``models.entry_from_spec``'s spec, the
    driver's identity of that model and ``model_files``); ``threads`` the intra-op threads of a
    bundle whose profile leaves them to onnxruntime (this worker's CPUs). Nothing loads before
    ``prepare``; every method blocks until done.
    """

    def __init__(
        self, settings: str, models: str, reference: str | None = None, threads: int = 0
    ) -> None:
        self.settings = EvalSettings(**json.loads(settings))
        self.models = json.loads(models)
        self.reference = reference
        self.threads = threads
        self.env: Any = None
        self.policies: dict[str, Any] = {}
        self.node = node_name()

    # -- what the driver calls (each returns JSON text) ----------------------------------------
    def where(self) -> str:
        """``{"node", "pid"}``: which node and process this worker is."""
        return json.dumps({"node": self.node, "pid": os.getpid()})

    def prepare(self) -> str:
        """Check every model's files against the driver's, load the env and every model.

        ``{"policies": {label: policy name}}``, or ``{"error": "node ...: ..."}``.
        """
        return self._guarded(self._prepare, None)

    def episode(self, task: str) -> str:
        """Run one episode (``{"seed", "episode_id", "closed_loop": [labels], "fidelity":
        [labels], "reference_result": stored data or null}``) for the models it names.

        ``{"episode_id", "items": [{"kind", "model", "data"}]}``, or an error.
        """
        spec = json.loads(task)
        return self._guarded(lambda: self._episode(spec), spec.get("episode_id"))

    def fast_action(self, label: str) -> str:
        """``measure_fast_action`` of one model on the run's first frames, as a serial run does."""
        return self._guarded(lambda: {"fast_action": self._fast_action(label)}, None)

    def stats(self) -> str:
        """``{"peak_rss_bytes", "gpu_memory_bytes": {label: bytes or null}}`` of this process."""
        gpu = {label: _gpu_memory(p) for label, p in self.policies.items()}
        return json.dumps({"peak_rss_bytes": peak_rss_bytes(), "gpu_memory_bytes": gpu})

    def close(self) -> None:
        if self.env is not None:
            self.env.__exit__(None, None, None)
            self.env = None

    # -- the work ----------------------------------------------------------------------------
    def _guarded(self, work, episode_id: str | None) -> str:
        where = f"node {self.node}" + (f", episode {episode_id}" if episode_id else "")
        try:
            return json.dumps(work())
        except MemVLNError as exc:
            text = str(exc)
            return json.dumps({"error": text if text.startswith("node ") else f"{where}: {text}"})
        except Exception as exc:  # noqa: BLE001 - a bug: back to the driver with its traceback
            return json.dumps(
                {
                    "error": f"{where}: {type(exc).__name__}: {exc}",
                    "traceback": traceback.format_exc(),
                }
            )

    def _prepare(self) -> dict[str, Any]:
        from memvln_edge.evaluation.models import entry_from_spec  # the factory: onnxruntime

        cache: dict = {}
        for model in self.models:
            spec = model["spec"]
            check_files(Path(spec["path"]), model["files"], self.node)
            try:
                entry, _ = entry_from_spec(spec, cache, self.threads)
                if entry.identity != model["identity"]:
                    raise MemVLNError(
                        f"{spec['path']}: {entry.kind} identity {entry.identity} here differs "
                        f"from the driver's {model['identity']}; expected the same model on every "
                        "node (shared storage)"
                    )
                self.policies[spec["label"]] = entry.factory()
            except MemVLNError as exc:
                raise MemVLNError(f"node {self.node}: model {spec['label']!r}: {exc}") from None
        env, _ = make_env(self.settings.env, self.settings.resolution)
        self.env = env.__enter__()
        return {"policies": {label: p.name for label, p in self.policies.items()}}

    def _episode(self, task: dict[str, Any]) -> dict[str, Any]:
        family = parse_env_spec(self.settings.env).family
        (episode,) = make_episodes(family, [int(task["seed"])])
        if episode.episode_id != task["episode_id"]:
            raise RuntimeError(f"seed {task['seed']} made {episode.episode_id}, not the task's")
        runs: dict[str, EpisodeResult] = {}
        if task.get("reference_result") is not None:
            runs[self.reference] = EpisodeResult.from_json(task["reference_result"])
        items = []
        for label in task["closed_loop"]:
            result = run_policy_episode(
                self.env, episode, self.policies[label], self.settings.max_steps, label
            )
            runs[label] = result
            items.append({"kind": "episode", "model": label, "data": result.to_json()})
        for label in task["fidelity"]:
            fid = replay_episode(self.env, episode, runs[self.reference], self.policies[label])
            items.append({"kind": "fidelity", "model": label, "data": fid.to_json()})
        return {"episode_id": episode.episode_id, "items": items}

    def _fast_action(self, label: str) -> dict[str, Any] | None:
        s = self.settings
        family = parse_env_spec(s.env).family
        count = min(s.fast_action_frames, s.episodes)
        episodes = make_episodes(family, range(s.seed, s.seed + count))
        frames = [self.env.reset(ep) for ep in episodes]
        return measure_fast_action(
            self.policies[label], frames, episodes[0].instruction, repeats=s.fast_action_repeats
        )
