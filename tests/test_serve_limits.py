"""memvln-edge serve against careless and hostile requests (tiny fp32 bundle, loopback): every
StartEpisode field bounded before any work (pyramid sides and frames, instruction bytes and
tokens, executor limits, the session's memory plan), custom pyramids freed with their last
session, undecodable bytes INVALID_ARGUMENT, and the token file and /metrics checked."""

from __future__ import annotations

import os
import urllib.error
import urllib.request

import pytest

grpc = pytest.importorskip("grpc")
pytest.importorskip("grpc_health")

from memvln_edge.cli import main  # noqa: E402
from memvln_edge.errors import MemVLNError  # noqa: E402
from memvln_edge.executor import ExecutorConfig  # noqa: E402
from memvln_edge.serve import memvln_pb2 as pb  # noqa: E402
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc  # noqa: E402
from memvln_edge.serve.metrics import ServeMetrics  # noqa: E402
from memvln_edge.serve.server import MAX_PYRAMIDS, PolicyServer, ServeConfig  # noqa: E402

INVALID, EXHAUSTED = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.fixture(scope="module")
def base_policy(fp32_bundle):
    from memvln_edge.profiles import load_profile
    from memvln_edge.serve.cli import load_base_policy

    return load_base_policy(fp32_bundle, load_profile("cpu"))


def serving(policy, **config):
    return PolicyServer(policy, ServeConfig(port=0, **config)).start()


@pytest.fixture
def server(base_policy):
    s = serving(base_policy, max_sessions=8, max_instruction_tokens=16)
    yield s
    s.stop(grace=0)


@pytest.fixture
def stub(server):
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        yield pb_grpc.PolicyStub(channel)


def status_of(call):
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value.code(), err.value.details()


def start(stub, instruction="go to the door", **fields):
    return stub.StartEpisode(pb.StartEpisodeRequest(instruction=instruction, **fields))


def end(stub, reply):
    return stub.EndEpisode(
        pb.EndEpisodeRequest(session_id=reply.session_id, session_secret=reply.session_secret)
    )


def test_pyramids_past_the_servers_limits_are_refused_before_any_work(server, stub, base_policy):
    own = base_policy.pyramid
    side, frames = max(own.resolutions), sum(own.counts)
    cases = {
        "8192 px": ([1, 0, 0], [8192, 128, 128], "768 px at most"),
        "1536 px": ([1, 0, 0], [1536, 128, 128], f"at most {side} px (the server's"),
        "above the loaded side": ([1, 0, 0], [side + 32, 128, 128], "--max-resolution"),
        "a million frames": ([1_000_000, 0, 0], [], f"expected at most {frames} (the server's"),
        "one frame too many": ([frames + 1, 0, 0], [], "--max-frames"),
        "not a multiple of 32": ([], [100, 64, 32], "multiples of 32"),
        "no immediate frame": ([0, 1, 1], [], "at least one immediate frame"),
    }
    for name, (counts, resolutions, text) in cases.items():
        pyramid = pb.Pyramid(counts=counts, resolutions=resolutions)
        code, details = status_of(lambda p=pyramid: start(stub, pyramid=p))
        assert code == INVALID and text in details, (name, details)
    assert len(server.service.sessions) == 0 and len(server.service.pyramids) == 0
    # Within the limits: a smaller pyramid is served, and Info says what the limits are.
    small = start(stub, pyramid=pb.Pyramid(counts=[1, 1, 1], resolutions=[64, 64, 32]))
    assert list(small.pyramid.counts) == [1, 1, 1]
    info = stub.Info(pb.InfoRequest())
    assert (info.max_resolution, info.max_frames, info.max_instruction_tokens) == (
        side,
        frames,
        16,
    )
    end(stub, small)


def test_server_limits_are_checked_at_start(base_policy):
    for config, text in (
        ({"max_resolution": 800}, "max_resolution 800 is not valid; expected an integer 32..768"),
        ({"max_instruction_tokens": 0}, "max_instruction_tokens 0 is not valid"),
        ({"max_streams": 0}, "max_streams 0 is not valid"),
        ({"stream_idle_s": float("inf")}, "stream_idle_s inf is not valid"),
    ):
        with pytest.raises(MemVLNError, match=text.replace("(", r"\(").replace(".", r"\.")):
            ServeConfig(**config)
    # A limit below the loaded pyramid itself cannot serve even the default session.
    with pytest.raises(MemVLNError, match="the loaded bundle's own pyramid"):
        PolicyServer(base_policy, ServeConfig(port=0, max_resolution=32))


def test_instructions_are_bounded_in_bytes_then_tokens(server, stub):
    code, details = status_of(lambda: start(stub, "go " * 40))  # 40 tokens, 120 bytes
    assert code == INVALID and "tokens; expected at most 16 (the server's" in details
    # 64 KiB is refused on its size, before a tokenizer sees it; the message stays short.
    code, details = status_of(lambda: start(stub, "x" * 65536))
    assert code == INVALID and "65,536 bytes; expected at most 256" in details
    assert len(details) < 200
    assert len(server.service.sessions) == 0
    end(stub, start(stub, "walk to the red chair."))  # a real one still fits


def test_executor_limits_are_finite_and_physical(server, stub, tmp_path):
    for value in (1e300, 5e-324, float("nan"), float("inf")):
        code, details = status_of(
            lambda v=value: start(stub, executor=pb.ExecutorSettings(mode="velocity", max_linear=v))
        )
        assert code == INVALID and "max_linear" in details and "0.01 to 10" in details, details
    with pytest.raises(MemVLNError, match="max_angular 20 is not valid"):
        ExecutorConfig(max_angular=20)
    profile = tmp_path / "fast.toml"
    base = (
        'providers = ["CPUExecutionProvider"]\nprecision = "fp32"\ndeadline_ms = 500\n'
        "[executor]\nmax_linear = 1e300\n"
    )
    profile.write_text(base)
    from memvln_edge.profiles import ProfileError, load_profile

    with pytest.raises(ProfileError, match="max_linear 1e"):
        load_profile(profile)


def test_a_sessions_memory_plan_is_counted_against_the_server_with_those_held(base_policy):
    from memvln_edge.spec import PyramidConfig

    own = base_policy.pyramid
    bigger = PyramidConfig(counts=(2, 2, 20), resolutions=(96, 96, 64))
    probe = serving(base_policy, memory_mb=1e6)
    budget = probe.service.budget
    one, big = budget.cost_mb(own), budget.cost_mb(bigger)
    probe.stop(grace=0)
    assert 0 < one < big  # what the budget below relies on
    # Room beside the model for n sessions of the server's pyramid (n >= 2), or one bigger.
    free = max(2 * one, big) * 1.0001
    n = int(free // one)
    s = serving(
        base_policy,
        memory_mb=1e6 - budget.free_mb + free,
        max_sessions=n + 2,
        max_frames=24,
        max_resolution=96,
    )
    try:
        with grpc.insecure_channel(f"127.0.0.1:{s.port}") as channel:
            stub = pb_grpc.PolicyStub(channel)
            held = [start(stub) for _ in range(n)]
            code, details = status_of(lambda: start(stub))
            assert code == EXHAUSTED and "MiB a session" in details, details
            assert f"({n} sessions hold the rest)" in details
            for reply in held[1:]:
                end(stub, reply)
            request = pb.Pyramid(counts=bigger.counts, resolutions=bigger.resolutions)
            code, details = status_of(lambda: start(stub, pyramid=request))
            assert code == EXHAUSTED and "expected a smaller pyramid" in details
            assert len(s.service.pyramids) == 0  # its refused fork was freed
            end(stub, held[0])
            assert s.service.budget.held_mb == pytest.approx(0.0, abs=1e-9)
            end(stub, start(stub, pyramid=request))  # alone it fits
    finally:
        s.stop(grace=0)


def test_custom_pyramid_slots_are_freed_with_their_last_session(server, stub):
    def pyramid(i):
        return pb.Pyramid(counts=[1, 1, i + 1], resolutions=[64, 32, 32])

    held = [start(stub, pyramid=pyramid(i)) for i in range(MAX_PYRAMIDS)]
    twin = start(stub, pyramid=pyramid(0))  # shares the first slot
    code, details = status_of(lambda: start(stub, pyramid=pyramid(MAX_PYRAMIDS)))
    assert code == EXHAUSTED and f"(at most {MAX_PYRAMIDS})" in details
    end(stub, held[0])  # the first pyramid still has its twin
    code, _ = status_of(lambda: start(stub, pyramid=pyramid(MAX_PYRAMIDS)))
    assert code == EXHAUSTED
    end(stub, twin)  # now no session uses it: its slot is free
    fresh = start(stub, pyramid=pyramid(MAX_PYRAMIDS))
    for reply in (*held[1:], fresh):
        end(stub, reply)
    assert len(server.service.pyramids) == 0
    assert start(stub).session_id  # the server's own pyramid never takes a slot


def raw_call(channel, method, data, streaming=False):
    if streaming:
        call = channel.stream_stream(f"/memvln.v1.Policy/{method}")
        return lambda: list(call(iter([data]), timeout=10))
    call = channel.unary_unary(f"/memvln.v1.Policy/{method}")
    return lambda: call(data, timeout=10)


GARBAGE = b"\xff\xff\xff\xff\xff"  # a field header promising more bytes than follow


def test_undecodable_requests_are_invalid_argument_not_internal(server, stub):
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        for method, streaming in (
            ("StartEpisode", False),
            ("Step", False),
            ("EndEpisode", False),
            ("Info", False),
            ("StepStream", True),
        ):
            code, details = status_of(raw_call(channel, method, GARBAGE, streaming))
            assert code == INVALID, (method, code, details)
            assert "do not parse as its message" in details, details
        # Invalid UTF-8 in a string field is undecodable too.
        bad_text = b"\x0a\x02\xc3\x28"  # field 1 (instruction), 2 bytes, not UTF-8
        code, _ = status_of(raw_call(channel, "StartEpisode", bad_text))
        assert code == INVALID
    assert 'memvln_faults_total{code="INVALID_ARGUMENT"} 6.0' in server.metrics.text()
    assert 'code="INTERNAL"' not in server.metrics.text()


def test_undecodable_bytes_without_the_token_are_unauthenticated(base_policy):
    s = serving(base_policy, token="tok-0123456789")
    try:
        with grpc.insecure_channel(f"127.0.0.1:{s.port}") as channel:
            code, _ = status_of(raw_call(channel, "StartEpisode", GARBAGE))
            assert code == grpc.StatusCode.UNAUTHENTICATED
            md = (("authorization", "Bearer tok-0123456789"),)
            call = channel.unary_unary("/memvln.v1.Policy/StartEpisode")
            code, _ = status_of(lambda: call(GARBAGE, timeout=10, metadata=md))
            assert code == INVALID
    finally:
        s.stop(grace=0)


@pytest.mark.parametrize(
    ("content", "mode", "message"),
    [
        ("tökén-123\n".encode(), 0o600, "not printable ASCII at offset 1"),
        (b"  \n\t\n", 0o600, "is empty or only whitespace"),
        (b"two words\n", 0o600, "not printable ASCII at offset 3"),
        (b"good-token-123\n", 0o640, "readable by group or others (mode 0640)"),
        (b"good-token-123\n", 0o604, "expected a file only its owner may read"),
    ],
)
def test_a_bad_token_file_is_refused_at_start_in_one_line(tmp_path, capsys, content, mode, message):
    token = tmp_path / "token"
    token.write_bytes(content)
    os.chmod(token, mode)
    assert main(["serve", "--bundle", str(tmp_path), "--token-file", str(token)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert "good-token" not in err[0] and "tök" not in err[0]  # the token is never echoed


def test_metrics_need_the_token_when_one_is_set():
    metrics = ServeMetrics()
    http, _ = metrics.serve_http(0, "127.0.0.1", token="tok-0123456789")
    url = f"http://127.0.0.1:{http.server_port}/metrics"
    try:
        for headers in ({}, {"Authorization": "Bearer wrong"}):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=10)
            assert err.value.code == 401
        ok = urllib.request.Request(url, headers={"Authorization": "Bearer tok-0123456789"})
        with urllib.request.urlopen(ok, timeout=10) as response:
            assert "memvln_sessions" in response.read().decode()
    finally:
        http.shutdown()
        http.server_close()


def test_a_long_instruction_in_a_local_run_is_one_line_and_exit_2(capsys):
    long = "walk forward " * 4000  # 52 KB: refused on its bytes before anything loads
    assert main(["run", "--instruction", long, "--max-steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bytes; expected at most 8,192 (--max-instruction-tokens" in err[0]
    assert len(err[0]) < 200


def test_a_local_run_counts_tokens_and_echoes_a_short_instruction(
    fp32_bundle, frames, tmp_path, capsys
):
    from PIL import Image

    Image.fromarray(frames[0]).save(tmp_path / "0.png")
    instruction = "go left " * 30  # 240 bytes, about 60 tokens
    argv = ["run", "--bundle", str(fp32_bundle), "--images", str(tmp_path)]
    argv += ["--instruction", instruction]
    assert main([*argv, "--max-instruction-tokens", "20"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tokens; expected at most 20 (--max-instruction-tokens)" in err[0]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "... (240 characters)" in err and instruction not in err
