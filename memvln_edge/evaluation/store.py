"""The results store: one JSON line per finished (kind, model, episode, config hash) in
``OUT/results.jsonl``, so an interrupted run keeps what finished and a rerun skips it."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from memvln_edge.errors import Field, SettingError
from memvln_edge.evaluation.records import EvalSettings, ModelEntry

RESULTS_FILE = "results.jsonl"
CONFIG_FILE = "config.json"


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


class ResultStore:
    """``OUT/results.jsonl`` (one finished item a line) and ``OUT/config.json`` (what it holds).

    Opening refuses, as one line, an OUT whose results came from different settings or from a
    different model under the same label, unless ``overwrite`` (which discards all results).
    A line cut short by a kill is ignored; lines are flushed and fsynced as they are written.
    """

    def __init__(
        self, out: Path, settings: EvalSettings, models: Sequence[ModelEntry], overwrite: bool
    ) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise SettingError(
                "{} {}: exists and is not a directory; expected a directory", Field("out"), self.out
            )
        self.out.mkdir(parents=True, exist_ok=True)
        self.path = self.out / RESULTS_FILE
        hashed = settings.hashed()
        self.settings_hash = _digest(hashed)
        identities = {m.label: {"kind": m.kind, "identity": m.identity} for m in models}
        self.model_hash = {
            label: _digest([self.settings_hash, label, ident])
            for label, ident in identities.items()
        }
        config = {"settings": hashed, "settings_hash": self.settings_hash, "models": {}}
        config_path = self.out / CONFIG_FILE
        if config_path.is_file() and not overwrite:
            stored = json.loads(config_path.read_text())
            self._check_compatible(stored, hashed, identities)
            config["models"] = dict(stored.get("models", {}))
        elif overwrite and self.path.exists():
            self.path.unlink()
        config["models"].update(identities)
        tmp = config_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, config_path)
        self._items = self._load()

    def _check_compatible(
        self, stored: dict[str, Any], hashed: dict[str, Any], identities: dict[str, Any]
    ) -> None:
        old = stored.get("settings", {})
        changed = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in hashed.items() if old.get(k) != v]
        changed += [
            f"model {label!r} is a different {ident['kind']} now"
            for label, ident in identities.items()
            if stored.get("models", {}).get(label, ident) != ident
        ]
        if changed:
            raise SettingError(
                "{} {} holds results of different settings ({}); expected the same settings to "
                "resume, or {} to discard them",
                Field("out"),
                self.out,
                "; ".join(changed),
                Field("overwrite"),
            )

    def _load(self) -> dict[tuple[str, str, str, str], dict[str, Any]]:
        items: dict[tuple[str, str, str, str], dict[str, Any]] = {}
        if not self.path.is_file():
            return items
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
                items[(rec["kind"], rec["model"], rec["episode_id"], rec["config"])] = rec["data"]
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line cut short by an interruption
        return items

    def key_hash(self, label: str, reference: str | None = None) -> str:
        if reference is None:
            return self.model_hash[label]
        return _digest([self.model_hash[label], self.model_hash[reference]])

    def get(self, kind: str, label: str, episode_id: str, config: str) -> dict[str, Any] | None:
        return self._items.get((kind, label, episode_id, config))

    def put(self, kind: str, label: str, episode_id: str, config: str, data: dict) -> None:
        line = {"kind": kind, "model": label, "episode_id": episode_id, "config": config}
        line["data"] = data
        with open(self.path, "a+b") as fh:
            fh.seek(0, os.SEEK_END)
            if fh.tell() > 0:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":  # a partial line from a kill: never extend it
                    fh.write(b"\n")
            fh.write((json.dumps(line, allow_nan=False) + "\n").encode())
            fh.flush()
            os.fsync(fh.fileno())
        self._items[(kind, label, episode_id, config)] = data
