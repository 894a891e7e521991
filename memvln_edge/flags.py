"""The command line's side of the specs: flags shared by subcommands, parsed flags -> a spec, and
the one table that names a spec's fields as flags.

A field's flag is ``--`` and its name dashed (``max_steps``: ``--max-steps``; the last part of a
path, ``remote.token_file``: ``--token-file``) unless FLAGS names it; its argparse ``dest`` is the
flag's name underscored. ``from_args`` reads a spec from a Namespace by those names (a field whose
flag this subcommand lacks keeps its default), and the CLI prints a SettingError with
``flagged(exc, FLAGS)``, so an error names the flag the user typed. Adding a flag: a field in its
spec and a line in its parser (and a FLAGS entry only if the names differ).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any, TypeVar

from memvln_edge.errors import Field

# Field path -> flag, where the flag is not the field's last part dashed.
FLAGS: dict[str, str] = {
    "reuse.mode": "--reuse",
    "reuse.recompute": "--no-reuse",
    "read_timeout_s": "--read-timeout",
    "session_ttl_s": "--session-ttl",
    "token": "--token-file",
    "rate.rate": "--rate-limit",
    "rate.session_rate": "--session-rate-limit",
    "rate.burst": "--rate-burst",
    "ray.workers": "--ray-workers",
    "ray.cpus_per_worker": "--ray-cpus-per-worker",
    "ray.gpus_per_worker": "--ray-gpus-per-worker",
    "ray.retries": "--ray-retries",
}

T = TypeVar("T")


def dest(path: str) -> str:
    """The argparse dest of the flag that sets field ``path``."""
    return Field(path).flag(FLAGS)[2:].replace("-", "_")


def from_args(cls: type[T], args: argparse.Namespace, prefix: str = "", **values: Any) -> T:
    """``cls`` (a spec dataclass) from parsed flags: each field from its flag, a nested spec
    from its own fields' flags, a field without a flag on this subcommand its default;
    ``values`` go over all of them. Raises what ``cls`` raises (a SettingError naming fields)."""
    hints = typing.get_type_hints(cls)
    kwargs = dict(values)
    for f in dataclasses.fields(cls):
        if f.name in kwargs or not f.init:
            continue
        path = prefix + f.name
        if dataclasses.is_dataclass(hints[f.name]):
            kwargs[f.name] = from_args(hints[f.name], args, path + ".")
        elif hasattr(args, dest(path)):
            kwargs[f.name] = getattr(args, dest(path))
    return cls(**kwargs)


def add_bundle_flags(p: argparse.ArgumentParser) -> None:
    """How a bundle runs over its profile (run, ros2, eval and profile): PolicySpec's
    strict_provider and reuse."""
    p.add_argument("--strict-provider", action="store_true", help="refuse to fall back to CPU")
    p.add_argument(
        "--reuse",
        choices=("exact", "approximate"),
        default=None,
        help="bundle: KV reuse across steps, exact (the unchanged prefix) or approximate (every "
        "frame still held, keys re-rotated; docs/reuse.md). Default: the profile's (exact)",
    )
    p.add_argument(
        "--refresh",
        type=int,
        default=None,
        metavar="N",
        help="--reuse approximate: an exact step every N steps (1 = all exact, 0 = never; "
        "default: the profile's refresh)",
    )


def add_server_flags(p: argparse.ArgumentParser) -> None:
    """`run --server HOST:PORT` (and ros2's): the policy runs on a `memvln-edge serve`
    (PolicySpec.remote)."""
    p.add_argument(
        "--server",
        metavar="HOST:PORT",
        help="run the policy on a memvln-edge serve (instead of --bundle/--reference)",
    )
    p.add_argument("--token-file", help="--server: file holding the server's bearer token")
    p.add_argument("--server-ca", help="--server: PEM CA certificate to talk TLS to the server")
    p.add_argument(
        "--frame-format",
        default="raw",
        choices=("raw", "png", "jpeg"),
        help="--server: how frames travel (raw and png are exact; jpeg is lossy)",
    )
