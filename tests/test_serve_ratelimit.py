"""memvln-edge serve's rate limits: token buckets on a fake clock (no sleeps), the client key
(port rotation, IPv6 /64, x-forwarded-for only from a trusted proxy), a bounded client table; on
the in-process server, a flood from one address is RESOURCE_EXHAUSTED with a retry hint while a
robot stepping from the same address is never refused; the robot client's handling (STOP first,
no reconnect, the hint honoured); and `ros2`'s --max-instruction-tokens, as `run`'s."""

from __future__ import annotations

import numpy as np
import pytest

from memvln_edge.cli import main
from memvln_edge.errors import MemVLNError, SettingError
from memvln_edge.flags import FLAGS
from memvln_edge.serve.ratelimit import (
    REFUSED_COST,
    RateConfig,
    RateLimiter,
    TokenBucket,
    client_key,
    parse_proxies,
)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


# -- the buckets -------------------------------------------------------------------------------
def test_a_bucket_admits_its_burst_then_names_the_wait_and_refills_at_its_rate():
    b = TokenBucket(rate=10.0, burst=3, now=0.0)
    assert [b.take(1, 0.0) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert b.take(1, 0.0) == pytest.approx(0.1)  # nothing taken by a refusal
    assert b.take(1, 0.05) == pytest.approx(0.05)
    assert b.take(1, 0.1) == 0.0
    assert b.refill(100.0) == 3  # never above the burst


def test_refused_calls_go_into_debt_down_to_minus_the_burst():
    b = TokenBucket(rate=2.0, burst=4, now=0.0)
    for _ in range(10):
        b.charge(REFUSED_COST, 0.0)
    assert b.tokens == -4
    assert b.wait(0.0) == pytest.approx(2.5)  # (1 - -4) / 2: bounded, whatever was sent


def test_keys_are_independent_and_the_table_stays_bounded():
    clock = Clock()
    lim = RateLimiter(rate=1.0, burst=2, max_keys=8, clock=clock)
    assert lim.take("a") == lim.take("a") == 0.0 and lim.take("a") > 0
    assert lim.take("b") == 0.0  # another client is not charged for a's calls
    for i in range(1000):  # an attacker with many addresses: the table never grows past 8
        lim.take(f"10.0.{i // 256}.{i % 256}")
        assert len(lim) <= 8
    assert lim.evicted > 0
    clock.t += 10  # every bucket full again: they carry nothing and are dropped as keys come
    lim.take("c")
    assert len(lim) == 1 and lim.wait("c") == 0.0


def test_an_idle_key_is_forgotten_without_losing_state():
    clock = Clock()
    lim = RateLimiter(rate=1.0, burst=1, max_keys=8, clock=clock)
    lim.charge("a", REFUSED_COST)
    lim.take("b")
    clock.t += 1.5  # a still in debt, b full
    lim.take("c")
    assert lim.wait("a") > 0  # a's debt is kept: the drop stops at the first bucket not full


# -- the key -----------------------------------------------------------------------------------
def test_the_key_is_the_address_not_the_connection():
    assert client_key("ipv4:10.0.0.5:53122") == client_key("ipv4:10.0.0.5:40000") == "10.0.0.5"
    assert client_key("ipv4:10.0.0.6:53122") != "10.0.0.5"
    one = client_key("ipv6:[2001:db8:1:2::5]:443")
    assert one == client_key("ipv6:[2001:db8:1:2:ffff::9]:80") == "2001:db8:1:2::/64"
    assert client_key("ipv6:[2001:db8:1:3::5]:443") != one
    assert client_key("ipv6:[::ffff:10.0.0.5]:1") == "10.0.0.5"  # a dual-stack socket's view
    assert client_key("unix:/run/memvln.sock") == "unix"


def test_x_forwarded_for_counts_only_from_a_trusted_proxy():
    proxies = parse_proxies(["10.0.0.2", "10.1.0.0/16"])
    xff = [("x-forwarded-for", "1.2.3.4, 192.0.2.7, 10.1.5.5")]
    assert client_key("ipv4:198.51.100.1:5", xff, proxies) == "198.51.100.1"  # anyone's claim
    # From the proxy: the rightmost hop that is not a proxy (what a client writes further left
    # is its own claim and is never the key).
    assert client_key("ipv4:10.0.0.2:5", xff, proxies) == "192.0.2.7"
    assert client_key("ipv4:10.0.0.2:5", [("x-forwarded-for", "junk, 10.1.0.9")], proxies) == (
        "10.0.0.2"
    )
    assert client_key("ipv4:10.0.0.2:5", (), proxies) == "10.0.0.2"
    with pytest.raises(MemVLNError, match="--trusted-proxy 'nope' is not valid"):
        parse_proxies(["nope"])


@pytest.mark.parametrize(
    ("fields", "message", "flagged"),
    [
        ({"rate": -1.0}, "rate.rate -1.0 is not valid", "--rate-limit -1.0 is not valid"),
        ({"rate": float("inf")}, "rate.rate inf is not valid", "--rate-limit inf is not valid"),
        ({"session_rate": float("nan")}, "rate.session_rate nan", "--session-rate-limit nan"),
        ({"burst": 0}, "rate.burst 0 is not valid", "--rate-burst 0 is not valid"),
    ],
)
def test_bad_limits_are_refused_naming_the_field_and_the_cli_its_flag(fields, message, flagged):
    with pytest.raises(SettingError, match=message) as info:
        RateConfig(**fields)
    assert str(info.value.flagged(FLAGS)).startswith(flagged)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--rate-limit", "-5"], "--rate-limit -5.0 is not valid"),
        (["--rate-burst", "0"], "--rate-burst 0 is not valid"),
        (["--trusted-proxy", "10.0.0.300"], "--trusted-proxy '10.0.0.300' is not valid"),
    ],
)
def test_bad_rate_flags_are_one_line_and_exit_2(flags, message, capsys):
    pytest.importorskip("grpc")
    assert main(["serve", "--bundle", "nowhere", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


# -- on the server -----------------------------------------------------------------------------
grpc = pytest.importorskip("grpc")
pytest.importorskip("grpc_health")

from memvln_edge.policy import StepOutput  # noqa: E402
from memvln_edge.runtime.loop import LoopConfig  # noqa: E402
from memvln_edge.serve import memvln_pb2 as pb  # noqa: E402
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc  # noqa: E402
from memvln_edge.serve.client import RateLimited, RemotePolicy  # noqa: E402
from memvln_edge.serve.frames import encode_frame  # noqa: E402
from memvln_edge.serve.server import PolicyServer, ServeConfig  # noqa: E402
from memvln_edge.sources import ScriptedSource  # noqa: E402
from memvln_edge.spec import PyramidConfig  # noqa: E402

EXHAUSTED = grpc.StatusCode.RESOURCE_EXHAUSTED


class QuickPolicy:
    name = "quick"
    pyramid = PyramidConfig()

    def fork(self):
        return self

    def reset(self, instruction):
        pass

    def step(self, image):
        return StepOutput(action_id=2, logits=np.arange(10, dtype=np.float32))


def frame(v=1):
    return np.full((8, 8, 3), v, np.uint8)


@pytest.fixture
def limited():
    """A server with a client limit of 1 call/s (burst 10) and a session limit of 2/s (burst
    4), on a clock that moves only when the test says."""
    clock = Clock()
    config = ServeConfig(port=0, rate=RateConfig(rate=1.0, burst=10, session_rate=2.0))
    server = PolicyServer(QuickPolicy(), config)
    limits = server.service.limits
    limits.clock = limits.clients.clock = clock
    server.start()
    yield server, clock
    server.stop(grace=0)


def rpc_error(call):
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value


def test_a_flood_is_refused_early_while_a_robot_on_the_same_address_steps(limited):
    server, clock = limited
    target = f"127.0.0.1:{server.port}"
    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.PolicyStub(channel)
        robot = stub.StartEpisode(pb.StartEpisodeRequest(instruction="go"), timeout=10)
    flood = []
    for _ in range(20):  # a new channel (a new source port) for every call: the same key
        with grpc.insecure_channel(target) as channel:
            garbage = channel.unary_unary("/memvln.v1.Policy/Info")
            try:
                garbage(b"\xff" * 64, timeout=10)
            except grpc.RpcError as exc:
                flood.append(exc)
    codes = [e.code() for e in flood]
    # 10 tokens, 1 taken by the robot's StartEpisode; a refused call costs 5 in all.
    assert codes[:2] == [grpc.StatusCode.INVALID_ARGUMENT] * 2 and set(codes[2:]) == {EXHAUSTED}
    hint = dict(flood[-1].trailing_metadata())["grpc-retry-pushback-ms"]
    assert int(hint) > 1000 and f"retry after {hint} ms" in flood[-1].details()
    assert "client 127.0.0.1 is over this server's --rate-limit 1 calls/s" in flood[-1].details()
    with grpc.insecure_channel(target) as channel:
        stub = pb_grpc.PolicyStub(channel)
        # A session-bound call that does not check out gets its own answer (a robot whose
        # server failed over must learn NOT_FOUND), and deepens its client's debt.
        clock.t += 2.0  # the debt (-1) paid: one token
        wrong = pb.StepRequest(session_id=robot.session_id, session_secret="x" * 48)
        assert rpc_error(lambda: stub.Step(wrong, timeout=10)).code() == grpc.StatusCode.NOT_FOUND
        hint = dict(rpc_error(lambda: stub.Info(pb.InfoRequest(), timeout=10)).trailing_metadata())
        assert int(hint["grpc-retry-pushback-ms"]) == 5000  # 1 - (1 - 5) tokens at 1/s
        # The robot, stepping at 2/s from the same address, is never refused.
        for i in range(12):
            clock.t += 0.5
            step = pb.StepRequest(
                session_id=robot.session_id,
                session_secret=robot.session_secret,
                frame_id=i,
                **encode_frame(frame()),
            )
            assert stub.Step(step, timeout=10).action_id == 2
    text = server.metrics.text()
    assert 'memvln_rate_limited_total{scope="client"} 19.0' in text
    assert "memvln_rate_clients 1.0" in text


def test_a_session_over_its_own_budget_gets_a_hint_and_its_robot_stops_first(limited):
    server, clock = limited
    policy = RemotePolicy(f"127.0.0.1:{server.port}", deadline_ms=800, clock=clock)
    slept = []
    policy._sleep = lambda s: (slept.append(s), setattr(clock, "t", clock.t + s))
    policy.reset("go")
    for _ in range(4):  # the session's burst, at an instant
        assert policy.step(frame()).action_id == 2
    with pytest.raises(RateLimited) as err:
        policy.step(frame())
    assert err.value.retry_s == pytest.approx(0.5, abs=0.01)
    assert "--session-rate-limit 2 calls/s" in str(err.value)
    assert not policy._broken and not policy._lost  # nothing to reconnect, the session holds
    # The hint (500 ms) is over half the deadline: the next step faults without sending.
    refused = server.metrics.registry.get_sample_value
    sent = refused("memvln_rate_limited_total", {"scope": "session"})
    with pytest.raises(RateLimited, match="not sent"):
        policy.step(frame())
    assert refused("memvln_rate_limited_total", {"scope": "session"}) == sent == 1
    clock.t += 0.4  # 100 ms to go, under half the deadline: waited out, then sent
    assert policy.step(frame()).action_id == 2 and slept == [pytest.approx(0.1)]
    policy.close()


def test_a_stream_over_its_sessions_budget_ends_with_the_hint(limited):
    server, _ = limited
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
        stub = pb_grpc.PolicyStub(channel)
        r = stub.StartEpisode(pb.StartEpisodeRequest(instruction="go"), timeout=10)
        frames = [
            pb.StepRequest(
                session_id=r.session_id, session_secret=r.session_secret, frame_id=i,
                **encode_frame(frame(i)),
            )
            for i in range(8)
        ]  # fmt: skip
        call = stub.StepStream(iter(frames), timeout=10)
        replies = []
        err = rpc_error(lambda: replies.extend(call))
    assert err.code() == EXHAUSTED and f"session {r.session_id} is over" in err.details()
    assert len(replies) <= 4  # its burst; the 5th frame ended the stream
    assert int(dict(err.trailing_metadata())["grpc-retry-pushback-ms"]) == 500


def test_the_control_loop_stops_first_when_rate_limited_and_goes_on(limited):
    server, clock = limited

    class Sink:
        records = []

        def write(self, record):
            self.records.append(record)
            clock.t += 0.02  # the loop runs at 50 Hz; the session may step at 2

        def close(self):
            pass

    policy = RemotePolicy(f"127.0.0.1:{server.port}", deadline_ms=100, clock=clock)
    source = ScriptedSource([frame()] * 8)
    config = LoopConfig(instruction="go", on_fault="retry", ignore_stop=True, max_faults=100)
    with source:
        summary = policy.control_loop(policy, source, Sink(), config).run()
    actions = [r["action_id"] for r in Sink.records]
    assert actions[:4] == [2, 2, 2, 2] and actions[4:] == [0, 0, 0, 0]
    assert all("rate" in r["reason"] for r in Sink.records[4:])
    assert summary.faults == 4 and summary.steps == 8


# -- ros2 --max-instruction-tokens -------------------------------------------------------------
def test_ros2_bounds_the_instruction_as_run_does(fp32_bundle, capsys, monkeypatch):
    from memvln_edge.serve import ros2

    monkeypatch.setattr(ros2, "_rclpy", lambda: None)  # every check is before rclpy is used
    long = "walk forward " * 4000  # 52 KB: refused on its bytes before anything loads
    for argv, message in (
        (["--instruction", long], "bytes; expected at most 8,192 (--max-instruction-tokens"),
        (["--instruction", long, "--server", "127.0.0.1:1"], "bytes; expected at most 8,192"),
        (["--instruction", "go", "--max-instruction-tokens", "0"], "tokens 0 is not valid"),
        (
            ["--instruction", "go left " * 30, "--max-instruction-tokens", "20", "--bundle",
             str(fp32_bundle)],
            "tokens; expected at most 20 (--max-instruction-tokens)",
        ),
    ):  # fmt: skip
        assert main(["ros2", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0] and len(err[0]) < 200, err
