"""`eval` / `profile` sharded over Ray actors, into the same ``results.jsonl`` as a serial run.

    driver (this process)                                  Ray actors (EpisodeWorker), N of them
    ResultStore(OUT) ── what is missing, per episode ──> queue ── one episode, every model ──>
                     <── results lines as JSON text ──  ray.wait  <─────────────────────────────
    the only writer of results.jsonl: a line is written once, when its episode's reply arrives

A task is one episode for every model still missing there (closed loops in model order, then
each compared model's fidelity replay), so paired statistics never mix workers, and it is
exactly what the serial runner would have stored. The driver writes a reply's lines as it
arrives, so an interrupted sharded run resumes like a serial one, serially or sharded, and skips
what finished. A worker that dies (its process killed, its node gone) loses only its episode in
flight, which nothing was written for: the episode goes back to the front of the queue, for the
next free worker, and a new worker takes the dead one's place, at most ``retries`` times per
episode; a line already in the store is never
written again. ``ray`` is imported only here and only when a sharded run starts.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import logging
import math
import os
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from memvln_edge.errors import Field, MemVLNError, SettingError
from memvln_edge.evaluation.records import (
    EpisodeFidelity,
    EpisodeResult,
    EvalRun,
    EvalSettings,
    ModelEntry,
    ModelRun,
)
from memvln_edge.evaluation.runner import check_models
from memvln_edge.evaluation.store import ResultStore
from memvln_edge.evaluation.worker import EpisodeWorker, model_files

INSTALL = 'pip install "memvln-edge[ray]"'
RSS_NOTE = (
    "peak_rss_bytes is the largest peak resident set size (ru_maxrss) of the Ray workers that "
    "lived to the end of the run; each worker holds every model, so every model shows it"
)


class WorkerFailed(MemVLNError):
    """A worker hit a bug (its traceback was printed) or kept dying on one episode."""


def require_ray() -> None:
    """Raise MemVLNError (one line naming the install) when Ray is not installed."""
    if importlib.util.find_spec("ray") is None:
        where = "" if sys.version_info >= (3, 11) else " on Python >= 3.11 (Ray 2.61's wheels)"
        raise MemVLNError(f"--ray needs Ray, which is not installed; expected `{INSTALL}`{where}")


@dataclass(frozen=True)
class RayOptions:
    """Where and how wide: ``address`` None is $RAY_ADDRESS if set, else a local Ray with this
    machine's cores; ``workers`` None is as many as the cluster's resources hold."""

    address: str | None = None
    workers: int | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0
    retries: int = 3

    def __post_init__(self) -> None:
        """Raises SettingError naming the field (``ray.workers``; the CLI: ``--ray-workers``)."""
        if self.workers is not None and self.workers < 1:
            raise SettingError(
                "{} {} is not valid; expected N >= 1", Field("ray.workers"), self.workers
            )
        for name, value in (
            ("ray.cpus_per_worker", self.cpus_per_worker),
            ("ray.gpus_per_worker", self.gpus_per_worker),
        ):
            if not math.isfinite(value) or value < 0:
                raise SettingError(
                    "{} {:g} is not valid; expected a number >= 0", Field(name), value
                )
        if self.cpus_per_worker == 0 and self.gpus_per_worker == 0:
            raise SettingError(
                "{} 0 with no GPU is not valid; expected a worker to reserve CPUs or GPUs",
                Field("ray.cpus_per_worker"),
            )
        if self.retries < 0:
            raise SettingError(
                "{} {} is not valid; expected R >= 0", Field("ray.retries"), self.retries
            )

    def validate(self) -> RayOptions:
        """Checked at construction (``__post_init__``); returns self."""
        return self


@dataclass
class Worker:
    """One actor as the driver sees it: ``index`` counts every actor started in the run."""

    index: int
    actor: Any
    node: str = "?"
    pid: int | None = None
    ready: bool = False
    policies: dict[str, str] = field(default_factory=dict)


@dataclass
class _Task:
    episode_id: str
    seed: int
    closed_loop: list[str]
    fidelity: list[str]
    reference_result: dict[str, Any] | None
    attempts: int = 0

    def payload(self) -> str:
        return json.dumps(
            {
                "episode_id": self.episode_id,
                "seed": self.seed,
                "closed_loop": self.closed_loop,
                "fidelity": self.fidelity,
                "reference_result": self.reference_result,
            }
        )


# --------------------------------------------------------------------------------------------
# Ray: connecting and resources
# --------------------------------------------------------------------------------------------


def _import_ray():
    require_ray()
    import ray

    return ray


def _connect(ray: Any, address: str | None) -> bool:
    """Start or join Ray; True when this call started the session (and so shuts it down). An
    already initialised session (a notebook, a test) is used as it is."""
    if ray.is_initialized():
        return False
    target = address or os.environ.get("RAY_ADDRESS") or None
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
    try:
        if target is None:  # a local Ray in-process, with this machine's cores
            # Ray's usage statistics go to usage-stats.ray.io; a run of ours reports nothing
            # (docs/packages.md, "Network"), unless the user turned them on for themselves.
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            ray.init(address="local", include_dashboard=False, **quiet)
        else:
            ray.init(address=target, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MemVLNError(
            f"--ray {target or ''}: cannot start or reach Ray ({first}); expected the address "
            "`ray start --head` printed (host:6379 or ray://host:10001) or none for a local Ray"
        ) from None
    return True


def _worker_count(ray: Any, options: RayOptions) -> int:
    """``options.workers`` checked against the cluster, or as many as it holds. Raises
    MemVLNError when the cluster cannot place the workers asked for."""
    total = ray.cluster_resources()
    cpus, gpus = float(total.get("CPU", 0.0)), float(total.get("GPU", 0.0))
    fits = []
    if options.cpus_per_worker > 0:
        fits.append(int(cpus // options.cpus_per_worker))
    if options.gpus_per_worker > 0:
        fits.append(int(gpus // options.gpus_per_worker))
    room = min(fits)
    if options.workers is not None:
        if options.workers > room:
            raise MemVLNError(
                f"--ray-workers {options.workers} at {options.cpus_per_worker:g} CPU and "
                f"{options.gpus_per_worker:g} GPU each do not fit the cluster's {cpus:g} CPUs "
                f"and {gpus:g} GPUs; expected at most {room} workers (or smaller "
                "--ray-cpus-per-worker / --ray-gpus-per-worker)"
            )
        return options.workers
    if room < 1:
        raise MemVLNError(
            f"the cluster's {cpus:g} CPUs and {gpus:g} GPUs hold no worker of "
            f"{options.cpus_per_worker:g} CPU and {options.gpus_per_worker:g} GPU; expected "
            "GPU nodes for --ray-gpus-per-worker, or smaller per-worker resources"
        )
    return room


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def _worker_models(models: Sequence[ModelEntry]) -> str:
    """The models as JSON for the workers: spec with absolute paths, identity, file digests."""
    out = []
    for m in models:
        if m.spec is None:
            raise MemVLNError(
                f"model {m.label!r} has no spec; expected entries from "
                "models.entry_from_spec for a sharded run"
            )
        spec = {**m.spec, "path": str(Path(m.spec["path"]).resolve())}
        if spec["kind"] == "bundle" and Path(spec["profile"]).is_file():
            spec["profile"] = str(Path(spec["profile"]).resolve())
        out.append({"spec": spec, "identity": m.identity, "files": model_files(spec)})
    return json.dumps(out)


def _plan(
    store: ResultStore, episodes: list, models: Sequence[ModelEntry], reference: str | None
) -> list[_Task]:
    """One task per episode with something missing: which closed loops and replays to run."""
    tasks = []
    compared = [m.label for m in models if reference is not None and m.label != reference]
    for ep in episodes:
        closed = [
            m.label
            for m in models
            if store.get("episode", m.label, ep.episode_id, store.key_hash(m.label)) is None
        ]
        fid = [
            label
            for label in compared
            if store.get("fidelity", label, ep.episode_id, store.key_hash(label, reference)) is None
        ]
        ref_result = None
        if fid and reference not in closed:
            ref_result = store.get("episode", reference, ep.episode_id, store.key_hash(reference))
        if closed or fid:
            tasks.append(_Task(ep.episode_id, int(ep.seed), closed, fid, ref_result))
    return tasks


class _Pool:
    """The actors, the queue of tasks and what is in flight; the driver loop of the run."""

    def __init__(
        self,
        ray: Any,
        actor_class: Any,
        args: tuple,
        store: ResultStore,
        reference: str | None,
        options: RayOptions,
        name: str,
        on_result: Callable[[str, Worker], None] | None,
    ) -> None:
        self.ray, self.actor_class, self.args = ray, actor_class, args
        self.store, self.reference, self.options, self.name = store, reference, options, name
        self.on_result = on_result
        self.workers: list[Worker] = []
        self.started = 0
        self.pending: dict[Any, tuple[str, Worker, _Task | None]] = {}
        self.lost = 0  # episodes run again after their worker died
        self.duplicates = 0  # lines that arrived for an item already stored (not written)

    def start(self, count: int) -> None:
        for _ in range(count):
            self._spawn()

    def _spawn(self) -> Worker:
        actor = self.actor_class.remote(*self.args)
        worker = Worker(self.started, actor)
        self.started += 1
        self.workers.append(worker)
        self.pending[actor.where.remote()] = ("where", worker, None)
        self.pending[actor.prepare.remote()] = ("prepare", worker, None)
        return worker

    def _kill(self, worker: Worker) -> None:
        if worker in self.workers:
            self.workers.remove(worker)
        with contextlib.suppress(Exception):  # already gone
            self.ray.kill(worker.actor, no_restart=True)
        for ref, (_, w, _) in list(self.pending.items()):
            if w is worker:
                del self.pending[ref]

    def close(self) -> None:
        for worker in list(self.workers):
            self._kill(worker)

    def _busy(self, worker: Worker) -> bool:
        return any(w is worker and kind == "episode" for kind, w, _ in self.pending.values())

    def _dispatch(self, queue: deque) -> None:
        for worker in self.workers:
            if queue and worker.ready and not self._busy(worker):
                task = queue.popleft()
                self.pending[worker.actor.episode.remote(task.payload())] = (
                    "episode",
                    worker,
                    task,
                )

    def _reply(self, ref: Any) -> dict[str, Any] | None:
        """The reply's JSON, or None when the worker died first (RayActorError and kin)."""
        from ray.exceptions import ObjectLostError, RayActorError, WorkerCrashedError

        try:
            return json.loads(self.ray.get(ref))
        except (RayActorError, WorkerCrashedError, ObjectLostError):
            return None

    def _next(self, queue: deque) -> tuple[Worker, _Task, dict[str, Any]] | None:
        """Wait for one reply. A worker's where/prepare reply or its death is handled here (a
        lost episode goes back to ``queue``); an episode's reply is returned."""
        (ref,), _ = self.ray.wait(list(self.pending), num_returns=1)
        kind, worker, task = self.pending.pop(ref)
        reply = self._reply(ref)
        if reply is None:
            self._lost(worker, task, queue)
            return None
        if kind == "where":
            worker.node, worker.pid = reply["node"], reply["pid"]
            return None
        self._raise_error(reply)
        if kind == "prepare":
            worker.ready, worker.policies = True, reply["policies"]
            return None
        return worker, task, reply

    def run(self, tasks: list[_Task], bar: Any) -> None:
        """Block until every task's lines are stored. Raises MemVLNError / WorkerFailed."""
        queue = deque(tasks)
        while queue or any(kind == "episode" for kind, _, _ in self.pending.values()):
            self._dispatch(queue)
            done = self._next(queue)
            if done is None:
                continue
            worker, task, reply = done
            self._store(reply)
            bar.update(1)
            self._dispatch(queue)  # before the callback: the worker has its next episode
            if self.on_result is not None:
                self.on_result(task.episode_id, worker)

    def _lost(self, worker: Worker, task: _Task | None, queue: deque) -> None:
        self._kill(worker)
        if task is None:
            raise WorkerFailed(
                f"worker {worker.index} on node {worker.node} died while loading the models; "
                "expected a node with the memory for every model of the run (`ray logs` for why)"
            )
        task.attempts += 1
        if task.attempts > self.options.retries:
            raise WorkerFailed(
                f"episode {task.episode_id}: its worker died {task.attempts} times, last "
                f"worker {worker.index} on node {worker.node}; expected a worker that survives an "
                "episode (more --ray-retries, or `ray logs` for why)"
            )
        self.lost += 1
        print(
            f"{self.name}: worker {worker.index} on node {worker.node} died during episode "
            f"{task.episode_id}; running it again on the next free worker (retry "
            f"{task.attempts} of {self.options.retries}) and starting a new one in its place",
            file=sys.stderr,
        )
        queue.appendleft(task)
        self._spawn()

    def _raise_error(self, reply: dict[str, Any]) -> None:
        if "error" not in reply:
            return
        if "traceback" in reply:  # a bug on the worker: its traceback, then the one line
            sys.stderr.write(reply["traceback"])
            raise WorkerFailed(reply["error"])
        raise MemVLNError(reply["error"])

    def _store(self, reply: dict[str, Any]) -> None:
        episode_id = reply["episode_id"]
        for item in reply["items"]:
            kind, label = item["kind"], item["model"]
            key = self.store.key_hash(label, self.reference if kind == "fidelity" else None)
            if self.store.get(kind, label, episode_id, key) is not None:
                self.duplicates += 1  # already counted once: never twice
                continue
            self.store.put(kind, label, episode_id, key, item["data"])

    def any_ready(self) -> Worker:
        """A prepared worker (starting one when none is left), for the per-model measurements."""
        while not any(w.ready for w in self.workers):
            if not self.workers:
                self._spawn()
            self._next(deque())  # no episode is in flight after run(): only where/prepare
        return next(w for w in self.workers if w.ready)

    def call(self, worker: Worker, method: str, *args: Any) -> dict[str, Any]:
        reply = self._reply(getattr(worker.actor, method).remote(*args))
        if reply is None:
            raise WorkerFailed(f"worker {worker.index} on node {worker.node} died during {method}")
        self._raise_error(reply)
        return reply


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, done: int, workers: int, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(
        total=total,
        initial=done,
        desc=f"{workers} Ray workers",
        unit="episode",
        file=sys.stderr,
        leave=False,
    )


def run_models_ray(
    settings: EvalSettings,
    models: Sequence[ModelEntry],
    out: str | Path,
    reference: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    options: RayOptions | None = None,
    name: str = "memvln-edge",
    on_result: Callable[[str, Worker], None] | None = None,
) -> EvalRun:
    """``runner.run_models`` over Ray actors: the same results lines, the same EvalRun.

    Every entry needs its ``spec`` (``models.entry_from_spec``), whose paths every node must
    see. ``on_result(episode_id, worker)`` is called after each episode's lines are stored (the
    worker has its next episode by then). Blocks for the whole run. Raises MemVLNError for bad
    settings, an incompatible OUT, a cluster that cannot hold the workers, or a worker's one-line
    refusal (a file that differs on its node); WorkerFailed for a bug on a worker or an episode
    whose workers kept dying; KeyboardInterrupt propagates after the finished lines are stored.
    """
    options = (options or RayOptions()).validate()
    check_models(settings, models, reference)
    payload = _worker_models(models)  # before Ray starts: a bad path is one line, nothing begun
    episodes = settings.episode_set()
    ray = _import_ray()
    started = _connect(ray, options.address)
    pool = None
    try:
        room = _worker_count(ray, options)  # a cluster too small: refused before OUT is touched
        store = ResultStore(Path(out), settings, models, overwrite)
        tasks = _plan(store, episodes, models, reference)
        count = max(1, min(room, len(tasks)))
        actor_class = ray.remote(EpisodeWorker).options(
            num_cpus=options.cpus_per_worker,
            num_gpus=options.gpus_per_worker,
            max_restarts=0,
            max_task_retries=0,
            scheduling_strategy="SPREAD",
        )
        threads = max(1, int(options.cpus_per_worker))
        args = (json.dumps(asdict(settings)), payload, reference, threads)
        pool = _Pool(ray, actor_class, args, store, reference, options, name, on_result)
        if tasks:
            pool.start(count)
            bar = _bar(len(episodes), len(episodes) - len(tasks), count, progress)
            try:
                pool.run(tasks, bar)
            finally:
                bar.close()
        run = _collect(pool, settings, episodes, models, store, reference, tasks)
        _summary(pool, name, len(tasks))
        return run
    finally:
        if pool is not None:
            pool.close()
        if started:
            ray.shutdown()


def _collect(
    pool: _Pool,
    settings: EvalSettings,
    episodes: list,
    models: Sequence[ModelEntry],
    store: ResultStore,
    reference: str | None,
    tasks: list[_Task],
) -> EvalRun:
    """The EvalRun from the store, as ``run_models`` builds it, with the workers' measurements
    (fast-action timing on one worker, as a serial run times it; peak RSS; GPU memory)."""
    fresh = {(label, t.episode_id) for t in tasks for label in t.closed_loop}
    fast: dict[str, Any] = {}
    if settings.fast_action_frames:
        worker = pool.any_ready()
        for m in models:
            fast[m.label] = pool.call(worker, "fast_action", m.label)["fast_action"]
    replies = [pool._reply(w.actor.stats.remote()) for w in pool.workers if w.ready]
    stats = [r for r in replies if r is not None]  # a worker that died idle has none
    peaks = [s["peak_rss_bytes"] for s in stats if s["peak_rss_bytes"]]
    run = EvalRun(settings, episodes, reference, rss_note=RSS_NOTE)
    names = next((w.policies for w in pool.workers if w.policies), {})
    for m in models:
        key = store.key_hash(m.label)
        results = [
            EpisodeResult.from_json(store.get("episode", m.label, ep.episode_id, key))
            for ep in episodes
        ]
        mrun = ModelRun(
            m,
            names.get(m.label, results[0].policy if results else m.label),
            results,
            resumed_episodes=sum((m.label, ep.episode_id) not in fresh for ep in episodes),
        )
        if reference is not None and m.label != reference:
            fkey = store.key_hash(m.label, reference)
            mrun.fidelity = [
                EpisodeFidelity.from_json(store.get("fidelity", m.label, ep.episode_id, fkey))
                for ep in episodes
            ]
        mrun.fast_action = fast.get(m.label)
        mrun.peak_rss_bytes = max(peaks) if peaks else None
        gpu = [s["gpu_memory_bytes"].get(m.label) for s in stats]
        mrun.gpu_memory_bytes = max((g for g in gpu if g is not None), default=None)
        run.models[m.label] = mrun
    return run


def _summary(pool: _Pool, name: str, tasks: int) -> None:
    nodes = sorted({w.node for w in pool.workers})
    line = (
        f"{name}: {tasks} episodes on {pool.started} Ray workers over {len(nodes)} node(s)"
        if tasks
        else f"{name}: every episode was already in the results; nothing ran on Ray"
    )
    if pool.lost:
        line += f", {pool.lost} run again after a lost worker"
    if pool.duplicates:
        line += f", {pool.duplicates} duplicate lines not written"
    print(line, file=sys.stderr)
