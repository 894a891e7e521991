"""The specs check themselves naming fields; the CLIs print the same errors naming flags."""

from __future__ import annotations

import dataclasses

import pytest

from memvln_edge.errors import SettingError, flagged
from memvln_edge.flags import FLAGS, dest, from_args
from memvln_edge.policy_spec import DEFAULT_REFRESH, PolicySpec, RemoteSpec, ReuseConfig
from memvln_edge.profiles import load_profile
from memvln_edge.runtime.loop import LoopConfig


def _message(make) -> tuple[str, str]:
    with pytest.raises(SettingError) as info:
        make()
    return str(info.value), str(flagged(info.value, FLAGS))


@pytest.mark.parametrize(
    ("make", "field", "flag"),
    [
        (lambda: ReuseConfig(refresh=-1), "reuse.refresh -1 is not valid", "--refresh -1"),
        (
            lambda: ReuseConfig(mode="approximate", recompute=True),
            "reuse.recompute and approximate",
            "--no-reuse and approximate",
        ),
        (lambda: PolicySpec(reference="C", reuse=ReuseConfig(refresh=2)), "reuse.mode/", "--reuse/"),
        (lambda: PolicySpec(text_action=True), "text_action is a", "--text-action is a"),
        (lambda: PolicySpec(bundle="B", remote=RemoteSpec("h:1")), "bundle and remote.server", "--bundle and --server"),
        (lambda: RemoteSpec(token_file="t"), "remote.token_file is a remote.server", "--token-file is a --server"),
        (lambda: RemoteSpec("nope"), "remote.server 'nope'", "--server 'nope'"),
        (lambda: LoopConfig("go", read_timeout_s=0), "read_timeout_s 0", "--read-timeout 0"),
    ],
)  # fmt: skip
def test_a_spec_names_its_field_and_the_cli_its_flag(make, field, flag):
    text, cli = _message(make)
    assert text.startswith(field) and cli.startswith(flag), (text, cli)


def test_reuse_over_a_profile_keeps_its_defaults_and_refuses_a_lone_refresh():
    cpu = load_profile("cpu")
    assert ReuseConfig().over(cpu) == cpu and cpu.refresh == DEFAULT_REFRESH
    approx = ReuseConfig(mode="approximate", refresh=2).over(cpu)
    assert (approx.reuse, approx.refresh) == ("approximate", 2)
    text, cli = _message(lambda: ReuseConfig(refresh=3).over(cpu))
    assert cli.startswith("--refresh 3 is an approximate-reuse option; expected it with --reuse")
    profile_error = dataclasses.replace  # a profile's own refresh is checked by the same rule
    with pytest.raises(SettingError, match="^refresh -1 is not valid"):
        profile_error(cpu, refresh=-1)


def test_from_args_reads_each_field_by_its_flag_and_defaults_the_missing():
    from memvln_edge.cli import build_parser

    args = build_parser().parse_args(
        ["run", "--reuse", "approximate", "--refresh", "4", "--read-timeout", "3", "--sim", "x"]
    )
    spec = from_args(PolicySpec, args)
    assert spec.reuse == ReuseConfig("approximate", 4) and spec.remote == RemoteSpec()
    assert from_args(LoopConfig, args, instruction="go").read_timeout_s == 3.0
    serve = build_parser().parse_args(["serve", "--bundle", "B"])  # no reuse flags at all
    assert from_args(PolicySpec, serve) == PolicySpec(bundle="B")
    assert dest("reuse.recompute") == "no_reuse" and dest("remote.token_file") == "token_file"


def test_every_serve_flag_reaches_its_serve_config_field():
    from memvln_edge.cli import build_parser
    from memvln_edge.serve.cli import serve_config
    from memvln_edge.serve.ratelimit import RateConfig
    from memvln_edge.serve.server import ServeConfig

    flags = ["--port", "1234", "--max-sessions", "3", "--max-concurrent", "1",
             "--session-ttl", "5", "--max-pixels", "100", "--max-message-bytes", "1000",
             "--max-resolution", "64", "--max-frames", "4", "--max-instruction-tokens", "10",
             "--max-streams", "2", "--stream-idle-s", "3", "--rate-limit", "2",
             "--rate-burst", "3", "--session-rate-limit", "4", "--metrics-port", "9100"]  # fmt: skip
    config = serve_config(build_parser().parse_args(["serve", "--bundle", "B", *flags]))
    assert config == ServeConfig(
        port=1234, max_sessions=3, max_concurrent=1, session_ttl_s=5.0, max_pixels=100,
        max_message_bytes=1000, max_resolution=64, max_frames=4, max_instruction_tokens=10,
        max_streams=2, stream_idle_s=3.0, rate=RateConfig(rate=2.0, burst=3, session_rate=4.0),
        metrics_port=9100,
    )  # fmt: skip
    text, cli = _message(lambda: dataclasses.replace(config, host="0.0.0.0"))
    assert text.startswith("host 0.0.0.0 listens beyond this machine; expected token F")
    assert cli.startswith("--host 0.0.0.0 listens beyond this machine; expected --token-file F")
