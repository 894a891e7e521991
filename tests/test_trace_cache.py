"""MEMVLN_TRACE_CACHE: a part traced again is copied from the cache, byte for byte what tracing
writes, and any change to what decides the graph misses it."""

from __future__ import annotations

import torch
from torch import nn

from memvln_export import parts as P
from memvln_export import trace


class Scaled(nn.Module):
    def __init__(self, weight: torch.Tensor, gain: float) -> None:
        super().__init__()
        self.proj = nn.Linear(weight.shape[1], weight.shape[0], bias=False)
        self.proj.weight.data.copy_(weight)
        self.gain = gain

    def forward(self, x):
        return self.proj(x) * self.gain


class Closure(Scaled):
    def __init__(self, weight: torch.Tensor, gain: float) -> None:
        super().__init__(weight, 1.0)
        self.scale = lambda y: y * gain

    def forward(self, x):
        return self.scale(self.proj(x))


def _trace(module: nn.Module, path):
    ins = {"x": (torch.randn(2, 3, 8), {0: P._DYN, 1: P._DYN})}
    return P.trace_part(module, ins, ["y"], path)


def _files(path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(path.parent.iterdir())}


def test_a_cached_part_is_what_tracing_writes_and_changes_miss(tmp_path, monkeypatch):
    w = torch.randn(64, 8)  # 2 KiB: written as external data
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    monkeypatch.delenv(trace.TRACE_CACHE_ENV, raising=False)
    _trace(Scaled(w, 2.0), fresh / "part.onnx")  # no cache: traced, nothing kept
    assert sorted(_files(fresh / "part.onnx")) == ["part.onnx", "part.onnx.data"]

    cache = tmp_path / "cache"
    monkeypatch.setenv(trace.TRACE_CACHE_ENV, str(cache))
    traced = []
    real = trace._trace
    monkeypatch.setattr(trace, "_trace", lambda *a, **k: traced.append(1) or real(*a, **k))
    runs = []
    for name, module in [
        ("first", Scaled(w, 2.0)),
        ("again", Scaled(w.clone(), 2.0)),  # equal weights: a hit
        ("weight", Scaled(w + 1e-3, 2.0)),  # another weight: a miss
        ("gain", Scaled(w, 3.0)),  # a plain attribute the forward reads: a miss
        ("closure", Closure(w, 2.0)),  # a captured value it cannot hash: always a miss
        ("closure2", Closure(w, 2.0)),
    ]:
        (tmp_path / name).mkdir()
        before = len(traced)
        _trace(module, tmp_path / name / "part.onnx")
        runs.append(len(traced) - before)
    assert runs == [1, 0, 1, 1, 1, 1]
    assert _files(tmp_path / "again" / "part.onnx") == _files(fresh / "part.onnx")
    assert _files(tmp_path / "first" / "part.onnx") == _files(fresh / "part.onnx")
    assert len(list(cache.iterdir())) == 5  # and no staging directory left behind
    # the same module traced under another file name: the external data's location differs
    (tmp_path / "renamed").mkdir()
    _trace(Scaled(w, 2.0), tmp_path / "renamed" / "other.onnx")
    assert len(list(cache.iterdir())) == 6


def test_a_cache_that_cannot_be_written_is_passed_by(tmp_path, monkeypatch):
    (tmp_path / "a-file").write_text("not a directory")
    monkeypatch.setenv(trace.TRACE_CACHE_ENV, str(tmp_path / "a-file" / "cache"))
    (tmp_path / "out").mkdir()
    _trace(Scaled(torch.randn(4, 8), 2.0), tmp_path / "out" / "part.onnx")
    assert (tmp_path / "out" / "part.onnx").is_file()  # traced, the cache passed by
