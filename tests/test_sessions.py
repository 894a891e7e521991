"""Session creation: a provider the build has but cannot initialise is not a silent fallback."""

from __future__ import annotations

from pathlib import Path

import pytest

from memvln_edge.errors import MemVLNError
from memvln_edge.runtime import sessions


class _FakeSession:
    def __init__(self, path, sess_options=None, providers=None):
        self.requested = providers
        # what onnxruntime does when CUDA's libraries are missing: drops it without an error
        self.providers = [p for p in providers if p == "CPUExecutionProvider"]

    def get_providers(self):
        return self.providers


@pytest.fixture
def fake_cuda_build(monkeypatch):
    """onnxruntime with CUDA in its build, whose sessions cannot use it."""
    import onnxruntime as ort

    calls = []
    monkeypatch.setattr(
        sessions, "available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"]
    )
    monkeypatch.setattr(ort, "InferenceSession", _FakeSession)
    monkeypatch.setattr(ort, "preload_dlls", lambda *a, **k: calls.append(1), raising=False)
    monkeypatch.setattr(sessions, "_warned", set())
    return calls


def _config(strict: bool) -> sessions.SessionConfig:
    return sessions.SessionConfig(
        providers=("CUDAExecutionProvider", "CPUExecutionProvider"), strict=strict
    )


def test_strict_provider_refuses_a_session_that_dropped_cuda(fake_cuda_build):
    with pytest.raises(MemVLNError) as err:
        sessions.make_session(Path("decoder.onnx"), _config(strict=True))
    text = str(err.value)
    assert "['CUDAExecutionProvider']" in text and "runs on ['CPUExecutionProvider']" in text
    assert "\n" not in text and "--strict-provider" in text


def test_fallback_is_reported_once_and_gpu_libraries_are_preloaded_once(fake_cuda_build, capsys):
    for _ in range(3):
        s = sessions.make_session(Path("decoder.onnx"), _config(strict=False))
        assert s.get_providers() == ["CPUExecutionProvider"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "could not use them" in err[0] and "falling back" in err[0], err
    assert fake_cuda_build == [1]  # preload_dlls, once per process


def test_cpu_only_sessions_neither_preload_nor_warn(fp32_bundle, monkeypatch, capsys):
    import onnxruntime as ort

    calls = []
    monkeypatch.setattr(ort, "preload_dlls", lambda *a, **k: calls.append(1), raising=False)
    monkeypatch.setattr(sessions, "_warned", set())
    s = sessions.make_session(fp32_bundle / "decoder.onnx", sessions.SessionConfig())
    assert s.get_providers() == ["CPUExecutionProvider"]
    assert calls == [] and capsys.readouterr().err == ""
