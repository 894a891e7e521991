"""Per-client rate limits of a policy server: token buckets keyed by who is calling.

    a call ──> its client's key (peer IP; an IPv6 /64; behind a --trusted-proxy, the address the
    │          proxy appended to x-forwarded-for)
    ├─ unbound (Info, StartEpisode, StepStream's open, health, ...): 1 token of the client's
    │          bucket at entry, before its bytes are parsed; none left: RESOURCE_EXHAUSTED
    ├─ session-bound (Step, a StepStream frame, EndEpisode): nothing at entry; once the session
    │          and its secret check out, 1 token of that session's own bucket
    │          (--session-rate-limit), whatever address it comes from
    └─ refused (INVALID_ARGUMENT, NOT_FOUND, UNAUTHENTICATED, ALREADY_EXISTS): REFUSED_COST in
               all, from the client's bucket (the session's, once verified), into debt down to
               -burst. A session-bound call that does not check out still gets its own answer
               (NOT_FOUND: what makes a robot whose server failed over start a new episode); by
               then it has cost what a RESOURCE_EXHAUSTED would, and its client pays for it

Why these keys: a per-connection key (IP and port) is evaded by opening a new channel, so the key
is the address; IPv6 hands one host a /64, so that is one key. A robot fleet behind one NAT or an
untrusted proxy shares one address: its robots' steps still never touch the address's bucket (a
verified session pays its own), so a client flooding from the same address cannot stall them;
only unbound calls (a robot's StartEpisode) share the address's budget. x-forwarded-for is read
only from a peer inside --trusted-proxy (anyone can write that header).

Nothing here imports grpc. ``clock`` is injectable (monotonic seconds) so the buckets are tested
without sleeping. Thread-safe.
"""

from __future__ import annotations

import ipaddress
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from memvln_edge.errors import Field, MemVLNError, SettingError

# `memvln-edge serve` defaults. A robot makes a handful of unbound calls per episode (Info,
# StartEpisode, a reconnect's Info), so 20/s with a burst of 40 refuses no fleet behind one
# address starting its episodes together; a session steps at a profile's few Hz (the 100 ms
# deadline of the h100 profile: at most 10/s unary) or streams a 30 fps camera, so 60/s (burst
# 2 s of it) is twice the fastest of them.
DEFAULT_RATE = 20.0
DEFAULT_BURST = 40
DEFAULT_SESSION_RATE = 60.0
SESSION_BURST_S = 2.0  # a session's burst: this many seconds of its rate
REFUSED_COST = 5.0  # what a refused call costs in all (a good one costs 1)
MAX_CLIENTS = 4096  # client buckets held; past it the least recently seen is dropped
PUSHBACK_METADATA = "grpc-retry-pushback-ms"  # gRFC A6: a gRPC client's retry hint


class TokenBucket:
    """``rate`` tokens a second up to ``burst``; a balance may go down to ``-burst`` (debt from
    refused calls). Not thread-safe on its own (its owner locks)."""

    __slots__ = ("rate", "burst", "tokens", "stamp")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.stamp = float(burst), now

    def refill(self, now: float) -> float:
        if now > self.stamp:
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
        return self.tokens

    def take(self, cost: float, now: float) -> float:
        """0.0 and ``cost`` taken, or the seconds until ``cost`` tokens are there (nothing
        taken)."""
        self.refill(now)
        if self.tokens >= cost:
            self.tokens -= cost
            return 0.0
        return (cost - self.tokens) / self.rate

    def charge(self, cost: float, now: float) -> None:
        """Takes ``cost`` whatever is left, down to ``-burst``."""
        self.refill(now)
        self.tokens = max(-self.burst, self.tokens - cost)

    def wait(self, now: float) -> float:
        """Seconds until one token is there (0.0: there is one); takes nothing."""
        self.refill(now)
        return 0.0 if self.tokens >= 1.0 else (1.0 - self.tokens) / self.rate

    def full(self, now: float) -> bool:
        return self.refill(now) >= self.burst


class RateLimiter:
    """A bucket per key, at most ``max_keys`` of them. A full bucket holds no state, so idle
    keys are dropped as they refill; past ``max_keys`` the least recently used key goes (its
    debt with it: an attacker needs more than ``max_keys`` addresses for that)."""

    def __init__(
        self,
        rate: float,
        burst: float,
        max_keys: int = MAX_CLIENTS,
        clock: Callable[[], float] | None = None,
    ) -> None:
        import time

        if not (rate > 0 and rate < float("inf")) or not (burst >= 1 and burst < float("inf")):
            raise ValueError(f"rate {rate} / burst {burst}; expected rate > 0 and burst >= 1")
        self.rate, self.burst, self.max_keys = float(rate), float(burst), max_keys
        self.clock = clock or time.monotonic
        self._buckets: OrderedDict[str, TokenBucket] = OrderedDict()
        self._lock = threading.Lock()
        self.evicted = 0  # keys dropped while they still carried state (not full)

    def __len__(self) -> int:
        with self._lock:
            return len(self._buckets)

    def _bucket(self, key: str, now: float) -> TokenBucket:
        b = self._buckets.get(key)
        if b is not None:
            self._buckets.move_to_end(key)
            return b
        # Idle keys at the old end are full again: dropping them loses nothing.
        while self._buckets:
            oldest_key, oldest = next(iter(self._buckets.items()))
            if len(self._buckets) >= self.max_keys:
                self.evicted += not oldest.full(now)
            elif not oldest.full(now):
                break
            del self._buckets[oldest_key]
        b = self._buckets[key] = TokenBucket(self.rate, self.burst, now)
        return b

    def take(self, key: str, cost: float = 1.0) -> float:
        """0.0 when admitted (``cost`` taken), else the seconds to wait (nothing taken)."""
        with self._lock:
            now = self.clock()
            return self._bucket(key, now).take(cost, now)

    def charge(self, key: str, cost: float) -> None:
        """A refused call's extra cost, into debt down to -burst."""
        with self._lock:
            now = self.clock()
            self._bucket(key, now).charge(cost, now)

    def wait(self, key: str) -> float:
        """Seconds until ``key`` may make a call (0.0: now); takes nothing."""
        with self._lock:
            now = self.clock()
            b = self._buckets.get(key)
            return 0.0 if b is None else b.wait(now)


class SessionBudget:
    """One session's bucket (its lock is its own: sessions never wait on each other)."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float]) -> None:
        self.clock = clock
        self._bucket = TokenBucket(rate, burst, clock())
        self._lock = threading.Lock()

    def take(self, cost: float = 1.0) -> float:
        with self._lock:
            return self._bucket.take(cost, self.clock())

    def charge(self, cost: float) -> None:
        with self._lock:
            self._bucket.charge(cost, self.clock())


# -- keys --------------------------------------------------------------------------------------
def _address(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        a = ipaddress.ip_address(text.strip().strip("[]"))
    except ValueError:
        return None
    if isinstance(a, ipaddress.IPv6Address) and a.ipv4_mapped is not None:
        return a.ipv4_mapped  # a dual-stack socket's view of an IPv4 client
    return a


def peer_address(peer: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """The IP of a gRPC peer string (``ipv4:10.0.0.5:53122``, ``ipv6:[::1]:53122``); None for
    anything else (``unix:``, an unknown form)."""
    kind, _, rest = (peer or "").partition(":")
    if kind == "ipv4":
        return _address(rest.rpartition(":")[0])
    if kind == "ipv6":
        return _address(rest.rpartition(":")[0] if rest.startswith("[") else rest)
    return None


def address_key(a: ipaddress.IPv4Address | ipaddress.IPv6Address) -> str:
    """One key per IPv4 address, per IPv6 /64 (what one host or one site is handed)."""
    if isinstance(a, ipaddress.IPv6Address):
        return str(ipaddress.IPv6Network((a, 64), strict=False))
    return str(a)


def parse_proxies(values: Iterable[str]) -> tuple[Any, ...]:
    """--trusted-proxy values (addresses or CIDR networks). Raises MemVLNError (one line)."""
    nets = []
    for v in values:
        try:
            nets.append(ipaddress.ip_network(v.strip(), strict=False))
        except ValueError:
            raise MemVLNError(
                f"--trusted-proxy {v!r} is not valid; expected an IP address or network, e.g. "
                "10.0.0.2 or 10.0.0.0/24"
            ) from None
    return tuple(nets)


def client_key(peer: str, metadata: Sequence[tuple[str, Any]] = (), proxies: Sequence = ()) -> str:
    """The rate-limit key of a call from ``peer`` with invocation ``metadata``. From a trusted
    proxy, the rightmost x-forwarded-for address that is not itself a trusted proxy (the one the
    nearest untrusted hop wrote: what a client puts further left is its own claim); else the
    peer's address."""
    a = peer_address(peer)
    if a is None:  # a Unix socket (every caller there is one key), or a form gRPC never gives
        return (peer or "").partition(":")[0] or "unknown"
    if proxies and any(a in net for net in proxies):
        hops: list[str] = []
        for name, value in metadata or ():
            if name == "x-forwarded-for":
                if isinstance(value, bytes):
                    value = value.decode("latin-1")
                hops.extend(value.split(","))
        for hop in reversed(hops):
            h = _address(hop)
            if h is None:
                break  # a client's garbage: the proxy's own address is the key
            if not any(h in net for net in proxies):
                return address_key(h)
    return address_key(a)


@dataclass(frozen=True)
class RateConfig:
    """The limits; 0 turns one off. Raises SettingError naming the field (as ServeConfig's
    ``rate``: ``rate.burst``; the CLI names its flag, ``--rate-burst``)."""

    rate: float = 0.0
    burst: int = DEFAULT_BURST
    session_rate: float = 0.0
    proxies: tuple[Any, ...] = ()
    max_clients: int = MAX_CLIENTS

    def __post_init__(self) -> None:
        for name in ("rate", "session_rate"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (0 <= value < float("inf")):
                raise SettingError(
                    "{} {!r} is not valid; expected calls a second >= 0 (0: no limit)",
                    Field(f"rate.{name}"),
                    value,
                )
        if isinstance(self.burst, bool) or not isinstance(self.burst, int) or self.burst < 1:
            raise SettingError(
                "{} {!r} is not valid; expected an integer >= 1", Field("rate.burst"), self.burst
            )

    @property
    def session_burst(self) -> float:
        return max(1.0, self.session_rate * SESSION_BURST_S)
