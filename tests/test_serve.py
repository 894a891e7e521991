"""memvln-edge serve over gRPC on loopback (tiny fp32 bundle): the generated code, equivalence with
local runs, the streaming Step, every refusal's status, the token, health and metrics."""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

grpc = pytest.importorskip("grpc")
pytest.importorskip("grpc_health")

from memvln_edge.serve import memvln_pb2 as pb  # noqa: E402
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc  # noqa: E402
from memvln_edge.serve.frames import encode_frame  # noqa: E402
from memvln_edge.serve.server import PolicyServer, ServeConfig  # noqa: E402

SERVE = Path(__file__).resolve().parents[1] / "memvln_edge" / "serve"
INSTRUCTIONS = ("walk to the red chair.", "turn left at the door.", "go up the stairs and stop.")
MAX_MESSAGE = 256 * 1024


def test_generated_code_is_what_grpc_tools_makes_of_the_proto(tmp_path):
    pytest.importorskip("grpc_tools")
    root = SERVE.parents[1]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"-I{root}",
            f"--python_out={tmp_path}",
            f"--grpc_python_out={tmp_path}",
            str(SERVE / "memvln.proto"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    for name in ("memvln_pb2.py", "memvln_pb2_grpc.py"):
        fresh = (tmp_path / "memvln_edge" / "serve" / name).read_text()
        assert fresh == (SERVE / name).read_text(), (
            f"{name} is stale; regenerate it (memvln_edge/serve/__init__.py says how)"
        )


def test_nothing_in_the_serve_package_unpickles():
    for path in SERVE.glob("*.py"):
        text = path.read_text()
        assert "pickle" not in text and "marshal" not in text, path


@pytest.fixture(scope="module")
def base_policy(fp32_bundle):
    from memvln_edge.profiles import load_profile
    from memvln_edge.serve.cli import load_base_policy

    return load_base_policy(fp32_bundle, load_profile("cpu"))


@pytest.fixture(scope="module")
def server(base_policy):
    s = PolicyServer(
        base_policy,
        ServeConfig(
            port=0,
            max_sessions=5,
            max_concurrent=2,
            max_pixels=200 * 200,
            max_message_bytes=MAX_MESSAGE,
        ),
    ).start()
    yield s
    s.stop(grace=0)


@pytest.fixture
def stub(server):
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        yield pb_grpc.PolicyStub(channel)


def start(stub, instruction, **fields):
    """The StartEpisodeReply: its session_id and session_secret (``ids``) name the session."""
    return stub.StartEpisode(pb.StartEpisodeRequest(instruction=instruction, **fields))


def ids(session):
    """Request fields naming ``session`` (a StartEpisodeReply, or a bare id: no secret)."""
    if isinstance(session, str):
        return {"session_id": session}
    return {"session_id": session.session_id, "session_secret": session.session_secret}


def end(stub, session):
    return stub.EndEpisode(pb.EndEpisodeRequest(**ids(session)))


def step(stub, sid, frame, fmt="raw", frame_id=0):
    return stub.Step(pb.StepRequest(**ids(sid), frame_id=frame_id, **encode_frame(frame, fmt)))


def solo_runs(fp32_bundle, frames):
    """Each instruction alone, on a policy loaded the way `run --bundle` loads it."""
    from memvln_edge.profiles import load_profile
    from memvln_edge.serve.cli import load_base_policy

    local = load_base_policy(fp32_bundle, load_profile("cpu"))
    runs = {}
    for instr in INSTRUCTIONS:
        p = local.fork()
        p.reset(instr)
        runs[instr] = [p.step(f) for f in frames]
    return runs


def test_three_interleaved_sessions_act_exactly_like_their_solo_local_runs(
    fp32_bundle, server, stub, frames
):
    frames = frames[:7]
    solo = solo_runs(fp32_bundle, frames)
    sids = {instr: start(stub, instr) for instr in INSTRUCTIONS}
    assert len({s.session_id for s in sids.values()}) == 3
    for i, f in enumerate(frames):
        # A different order each step, and the second session sends PNG: exact too.
        order = INSTRUCTIONS[i % 3 :] + INSTRUCTIONS[: i % 3]
        for instr in order:
            reply = step(stub, sids[instr], f, "png" if instr == INSTRUCTIONS[1] else "raw", i)
            want = solo[instr][i]
            assert reply.action_id == want.action_id and reply.frame_id == i
            np.testing.assert_array_equal(np.asarray(reply.logits, np.float32), want.logits)
            assert (reply.tokens_recomputed, reply.tokens_reused) == (
                want.tokens_recomputed,
                want.tokens_reused,
            )
            assert reply.step == i and list(reply.low_level)  # cpu profile: low_level steps
            assert reply.server_reply_time >= reply.server_receive_time > 0
            assert {"decoder", "queue", "decode", "server"} <= set(reply.latency_ms)
    assert any(r.tokens_reused for r in solo[INSTRUCTIONS[0]][1:])  # the KV really is reused
    for sid in sids.values():
        assert end(stub, sid).steps == len(frames)


def test_the_streaming_step_answers_every_frame_in_order(fp32_bundle, server, stub, frames):
    frames = frames[:4]
    sid = start(stub, INSTRUCTIONS[2], executor=pb.ExecutorSettings(mode="velocity"))
    requests = (
        pb.StepRequest(**ids(sid), frame_id=i, capture_time=100.0 + i, **encode_frame(f))
        for i, f in enumerate(frames)
    )
    replies = list(stub.StepStream(requests))
    assert [r.frame_id for r in replies] == [0, 1, 2, 3]
    assert [r.capture_time for r in replies] == [100.0, 101.0, 102.0, 103.0]
    # Newest frame only: a frame still queued when the next one arrives is superseded (how many
    # are depends on the scheduler, even the first), but nothing replaces the last frame.
    decided = [r for r in replies if not r.superseded]
    assert decided and decided[-1].frame_id == len(frames) - 1
    assert [r.step for r in decided] == list(range(len(decided)))
    # The policy stepped exactly the decided frames, in order: a solo run on them matches.
    solo = solo_runs(fp32_bundle, [frames[r.frame_id] for r in decided])[INSTRUCTIONS[2]]
    for r in decided:
        assert r.action_id == solo[r.step].action_id
        assert r.HasField("velocity") and not r.low_level
    end(stub, sid)


def status_of(call):
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value.code(), err.value.details()


def test_bad_input_gets_a_precise_status_and_leaves_other_sessions_alone(
    fp32_bundle, server, stub, frames
):
    from PIL import Image

    solo = solo_runs(fp32_bundle, frames[:3])[INSTRUCTIONS[0]]
    good = start(stub, INSTRUCTIONS[0])
    assert step(stub, good, frames[0]).action_id == solo[0].action_id
    victim = start(stub, INSTRUCTIONS[1])

    big = io.BytesIO()
    Image.new("RGB", (250, 250)).save(big, format="PNG")
    cases = {
        "unknown session": (
            lambda: step(stub, "no-such-session", frames[0]),
            grpc.StatusCode.NOT_FOUND,
            "not open on this server",
        ),
        "undecodable image": (
            lambda: stub.Step(pb.StepRequest(**ids(victim), encoded=b"GIF89a....")),
            grpc.StatusCode.INVALID_ARGUMENT,
            "not a JPEG or PNG",
        ),
        "truncated PNG": (
            lambda: stub.Step(
                pb.StepRequest(
                    **ids(victim), **{"encoded": encode_frame(frames[0], "png")["encoded"][:60]}
                )
            ),
            grpc.StatusCode.INVALID_ARGUMENT,
            "cannot be decoded",
        ),
        "too many pixels": (
            lambda: stub.Step(pb.StepRequest(**ids(victim), encoded=big.getvalue())),
            grpc.StatusCode.INVALID_ARGUMENT,
            "250x250 = 62,500 pixels; expected at most 40,000",
        ),
        "raw size mismatch": (
            lambda: stub.Step(
                pb.StepRequest(**ids(victim), raw=pb.RawImage(rgb=b"\0" * 10, width=4, height=4))
            ),
            grpc.StatusCode.INVALID_ARGUMENT,
            "expected width x height x 3",
        ),
        "no frame": (
            lambda: stub.Step(pb.StepRequest(**ids(victim))),
            grpc.StatusCode.INVALID_ARGUMENT,
            "has no frame",
        ),
        "oversized message": (
            lambda: stub.Step(pb.StepRequest(**ids(victim), encoded=b"\0" * (MAX_MESSAGE + 1))),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "",
        ),
        "bad executor mode": (
            lambda: start(stub, "go", executor=pb.ExecutorSettings(mode="teleport")),
            grpc.StatusCode.INVALID_ARGUMENT,
            "mode 'teleport' is not valid",
        ),
        "bad pyramid": (
            lambda: start(stub, "go", pyramid=pb.Pyramid(counts=[1, 2])),
            grpc.StatusCode.INVALID_ARGUMENT,
            "expected 3 values",
        ),
        "unknown session on EndEpisode": (
            lambda: stub.EndEpisode(pb.EndEpisodeRequest(session_id="no-such-session")),
            grpc.StatusCode.NOT_FOUND,
            "not open",
        ),
    }
    for name, (call, code, text) in cases.items():
        try:
            got, details = status_of(call)
        except Exception as exc:  # pragma: no cover - a clearer failure than a bare raise
            raise AssertionError(f"{name}: no RpcError ({exc!r})") from exc
        assert got == code, (name, got, details)
        assert text in (details or ""), (name, details)
    # The well-behaved session goes on exactly as it would alone.
    for i in (1, 2):
        reply = step(stub, good, frames[i])
        np.testing.assert_array_equal(np.asarray(reply.logits, np.float32), solo[i].logits)
    for sid in (good, victim):
        end(stub, sid)


def test_past_max_sessions_start_episode_is_resource_exhausted(server, stub):
    open_now = server.service.sessions
    sids = [start(stub, "go") for _ in range(server.config.max_sessions - len(open_now))]
    code, details = status_of(lambda: start(stub, "go"))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max-sessions" in details
    for sid in sids:
        end(stub, sid)
    assert start(stub, "go")  # room again


def test_health_and_metrics(server, stub, frames):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for service in ("", "memvln.v1.Policy"):
            reply = health.Check(health_pb2.HealthCheckRequest(service=service))
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
    sid = start(stub, "go")
    step(stub, sid, frames[0])
    text = server.metrics.text()
    assert 'memvln_steps_total{outcome="ok"}' in text
    assert 'memvln_stage_latency_seconds_bucket{le="+Inf",stage="decoder"}' in text
    assert "memvln_sessions " in text and 'memvln_faults_total{code="NOT_FOUND"}' in text


def test_a_token_server_refuses_calls_without_the_right_token(base_policy, frames):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    s = PolicyServer(base_policy, ServeConfig(port=0, token="s3cret-token")).start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{s.port}") as channel:
            stub = pb_grpc.PolicyStub(channel)
            request = pb.StartEpisodeRequest(instruction="go")
            for metadata, why in (
                ((), "no bearer token"),
                ((("authorization", "Bearer nope"),), "wrong"),
            ):
                code, details = status_of(
                    lambda md=metadata: stub.StartEpisode(request, metadata=md)
                )
                assert code == grpc.StatusCode.UNAUTHENTICATED and why in details
            health = health_pb2_grpc.HealthStub(channel)
            code, _ = status_of(lambda: health.Check(health_pb2.HealthCheckRequest()))
            assert code == grpc.StatusCode.UNAUTHENTICATED
            code, _ = status_of(lambda: list(stub.StepStream(iter([pb.StepRequest()]))))
            assert code == grpc.StatusCode.UNAUTHENTICATED
            md = (("authorization", "Bearer s3cret-token"),)
            sid = stub.StartEpisode(request, metadata=md)
            stub.Step(pb.StepRequest(**ids(sid), **encode_frame(frames[0])), metadata=md)
    finally:
        s.stop(grace=0)


def test_tls_with_a_self_signed_certificate(base_policy, frames, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("requires the openssl command to make a certificate")
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost",
            "-keyout",
            str(key),
            "-out",
            str(cert),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    s = PolicyServer(
        base_policy, ServeConfig(port=0, tls=(cert.read_bytes(), key.read_bytes()))
    ).start()
    try:
        creds = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        with grpc.secure_channel(f"localhost:{s.port}", creds) as channel:
            stub = pb_grpc.PolicyStub(channel)
            sid = start(stub, "go")
            assert step(stub, sid, frames[0]).action
        with grpc.insecure_channel(f"localhost:{s.port}") as plain:
            code, _ = status_of(lambda: pb_grpc.PolicyStub(plain).Info(pb.InfoRequest(), timeout=5))
            assert code == grpc.StatusCode.UNAVAILABLE
    finally:
        s.stop(grace=0)
