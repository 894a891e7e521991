"""The decoder-step protocol in one place (OnnxPolicy, export validation and calibration, tools).

    inputs_embeds [1, n, H], position_ids [3, 1, n], attention_mask [1, P + n], visual_mask
    [1, n], deepstack_embeds [n_ds, V, H], past_key_values.N.key/value [1, kv, P, hd]
    -> action_logits [1, 10], last_hidden_state [1, H], present.N.key/value [1, kv, P + n, hd]

One graph serves a full prefill (P = 0), the tokens after a reused prefix (past KV truncated to
it), a prefill cut into calls that each attend to the KV of the ones before, and one appended
token (the text-action baseline). Shapes come from the session's own static dims.

A decoder whose attention is com.microsoft.GroupQueryAttention (the exporter's "fused" attention)
can also run on a ``KVArena``: one buffer per layer, [1, kv, capacity, hd], bound as both the
past input and the present output. GroupQueryAttention then reads the first P positions (its
``seqlens_k``, from ``attention_mask``) and writes the n new ones after them in place, so a call
copies no KV at all, where a past of P tokens otherwise costs a contiguous copy of the reused
prefix and GroupQueryAttention's own copy of it into a new present (two copies of every reused
token's KV on every step). The arithmetic is the same: the same kernel over the same values.

The exporter's last layer (one query) is not GroupQueryAttention. In its default in-place form
(``optimizer.last_layer_attention: in-place``; ``DecoderRunner.last_in_place``, told by the
graph's present dim) its past input is the arena's whole buffer, bound as it is (positions from
P on masked out inside the graph), and its present is the n new tokens' KV, which the runner
writes after the P cached ones; fed arrays, the runner appends it to the past. An eager last
layer (earlier bundles) reads a contiguous copy of its past and returns a Concat of it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from memvln_edge.bundle import past_names, present_names

PAST_PREFIX = past_names(0)[0].split(".")[0] + "."  # "past_key_values."
KV = list[tuple[Any, Any]]  # per layer (key, value), each [1, kv_heads, tokens, head_dim]


class KVArena:
    """One episode's KV in place: per layer a key and a value buffer [1, kv, capacity, hd] that
    GroupQueryAttention reads as past and writes as present (``DecoderRunner.prefill_in``).
    ``length`` tokens are valid; ``views()`` is that KV as the arrays the rest of the runtime
    reads (views into the buffers, no copy). Grows (one copy) when a sequence outgrows it."""

    def __init__(self, runner: DecoderRunner, capacity: int) -> None:
        self.runner = runner
        self.length = 0
        self.buffers: list[tuple[np.ndarray, np.ndarray]] = []
        self._ort: list[tuple[Any, Any]] = []
        self._views: KV | None = None
        self.capacity = 0
        self.ensure(capacity)

    def ensure(self, capacity: int) -> None:
        """Room for ``capacity`` tokens, keeping the valid ones."""
        if capacity <= self.capacity:
            return
        import onnxruntime as ort

        r, n = self.runner, self.length
        shape = (1, r.num_kv_heads, capacity, r.head_dim)
        old = self.buffers
        self.buffers = [(np.zeros(shape, r.float_type), np.zeros(shape, r.float_type))
                        for _ in range(r.num_layers)]  # fmt: skip
        for (k, v), (k0, v0) in zip(self.buffers, old, strict=False):
            k[:, :, :n], v[:, :, :n] = k0[:, :, :n], v0[:, :, :n]
        self._ort = [(ort.OrtValue.ortvalue_from_numpy(k), ort.OrtValue.ortvalue_from_numpy(v))
                     for k, v in self.buffers]  # fmt: skip
        self.capacity = capacity
        self._views = None

    def views(self) -> KV:
        """The valid KV, [1, kv, length, hd] per layer (the same list until the next change)."""
        if self._views is None or self._views[0][0].shape[2] != self.length:
            n = self.length
            self._views = [(k[:, :, :n], v[:, :, :n]) for k, v in self.buffers]
        return self._views

    def holds(self, kv: KV | None) -> bool:
        """Whether ``kv`` lives in this arena's buffers (its tokens are in place, from 0)."""
        return kv is not None and np.may_share_memory(kv[0][0], self.buffers[0][0])

    def put(self, layer: int, start: int, key: np.ndarray, value: np.ndarray) -> None:
        """Write tokens [start, start + n) of one layer (numpy copes with overlapping sources)."""
        k, v = self.buffers[layer]
        n = key.shape[2]
        k[:, :, start : start + n] = key
        v[:, :, start : start + n] = value


def kv_in_place_by_default(optimizer: dict[str, Any], io_binding: bool) -> bool:
    """Whether a bundle's decoder runs on a KVArena unless told otherwise: its attention is
    GroupQueryAttention (the exporter's "fused") and its outputs stay on the host."""
    return optimizer.get("attention") == "fused" and not io_binding


def last_layer_fused(optimizer: dict[str, Any]) -> bool:
    """Whether a bundle's last decoder layer is GroupQueryAttention too (exports since the
    manifest records it; earlier fused bundles have an eager last layer)."""
    return optimizer.get("last_layer_attention") == "fused"


def _host(value: Any) -> np.ndarray:
    """A feed as a host array (an OrtValue's copy)."""
    return value if isinstance(value, np.ndarray) else value.numpy()


class DecoderOutput(NamedTuple):
    action_logits: np.ndarray  # [1, 10], the last position's
    last_hidden: np.ndarray  # [1, H], final-norm hidden of the last position
    presents: KV  # the KV of every token so far
    runs: int  # decoder session runs it took


class DecoderRunner:
    """Runs one decoder session. ``chunk``: prefill in calls of at most this many tokens (0: one
    call). ``io_binding``: outputs allocated on the provider's device (default: off on the CPU
    provider, on otherwise). Holds no episode state: forks of a policy share one runner."""

    def __init__(self, session: Any, io_binding: bool | None = None, chunk: int = 0) -> None:
        self.session = session
        inputs = {i.name: i for i in session.get_inputs()}
        self.num_layers = 0
        while past_names(self.num_layers)[0] in inputs:
            self.num_layers += 1
        _, self.num_kv_heads, _, self.head_dim = inputs[past_names(0)[0]].shape
        self.num_deepstack, _, self.hidden_size = inputs["deepstack_embeds"].shape
        embeds_type = inputs["inputs_embeds"].type
        self.float_type = np.float16 if "float16" in embeds_type else np.float32
        self.providers = session.get_providers()
        self.io_binding = (
            (self.providers[0] != "CPUExecutionProvider") if io_binding is None else io_binding
        )
        self.chunk = chunk
        self.outputs = ["action_logits", "last_hidden_state"]
        self.outputs += [n for i in range(self.num_layers) for n in present_names(i)]
        # The layers whose past and present share a KVArena's buffers (share_kv()); the others
        # run on a KVArena through a contiguous copy of their past, except an in-place last
        # layer, which reads the arena's buffer as it is.
        self.shared_layers: frozenset[int] = frozenset()
        # An in-place last layer (memvln-export --last-layer-attention in-place): its present is
        # the new tokens' KV only (the contract's "seq" dim), appended here.
        last = {o.name: o for o in session.get_outputs()}.get(present_names(self.num_layers - 1)[0])
        self.last_in_place = last is not None and last.shape[2] == "seq"

    def share_kv(self, last_layer: bool = False) -> None:
        """Bind a KVArena in place for the exporter's fused (GroupQueryAttention) layers: every
        layer but the last, and the last too with ``last_layer`` (a bundle whose manifest
        records ``optimizer.last_layer_attention: fused``; last_layer_fused()). Bundles whose
        last layer is eager (one query) run it through the copy, which is correct for any layer
        (as where the last layer is fused because every layer takes DeepStack)."""
        self.shared_layers = frozenset(range(self.num_layers - (0 if last_layer else 1)))

    # -- feeds -------------------------------------------------------------------------------
    def empty_kv(self) -> KV:
        empty = np.zeros((1, self.num_kv_heads, 0, self.head_dim), self.float_type)
        return [(empty, empty)] * self.num_layers

    def no_deepstack(self) -> np.ndarray:
        return np.zeros((self.num_deepstack, 0, self.hidden_size), self.float_type)

    def feeds(
        self,
        embeds: np.ndarray,
        position_ids: np.ndarray,
        visual_mask: np.ndarray,
        deepstack: np.ndarray,
        past: KV | None = None,
    ) -> dict[str, Any]:
        """One call's feeds: `embeds` [n, H], M-RoPE `position_ids` [3, n], `visual_mask` [n],
        `deepstack` [n_ds, V, H] of the n new tokens after the KV `past` (None: empty)."""
        past = self.empty_kv() if past is None else past
        n, p = embeds.shape[0], past[0][0].shape[2]
        feeds: dict[str, Any] = {
            "inputs_embeds": np.ascontiguousarray(embeds[None], dtype=self.float_type),
            "position_ids": np.ascontiguousarray(position_ids[:, None], dtype=np.int64),
            "attention_mask": np.ones((1, p + n), dtype=np.int64),
            "visual_mask": np.ascontiguousarray(visual_mask[None], dtype=bool),
            "deepstack_embeds": np.ascontiguousarray(deepstack, dtype=self.float_type),
        }
        for i, (k, v) in enumerate(past):
            feeds.update(zip(past_names(i), (k, v), strict=True))
        return feeds

    def token_feeds(self, embed: np.ndarray, position: int, past: KV) -> dict[str, Any]:
        """One appended text token (`embed` [1, H]) at M-RoPE position `position`."""
        positions = np.full((3, 1), position, dtype=np.int64)
        return self.feeds(embed, positions, np.zeros(1, bool), self.no_deepstack(), past)

    # -- calls -------------------------------------------------------------------------------
    def run(self, feeds: dict[str, Any]) -> DecoderOutput:
        """One session run (raises what onnxruntime raises)."""
        run = self._run_bound if self.io_binding else self._run
        out = run(feeds)
        presents = [(out[2 + 2 * i], out[3 + 2 * i]) for i in range(self.num_layers)]
        if self.last_in_place:  # its present is the new tokens': the KV of every token follows
            last = self.num_layers - 1
            past = [_host(feeds[name]) for name in past_names(last)]
            presents[last] = tuple(  # type: ignore[call-overload]
                np.concatenate([p, new], axis=2)
                for p, new in zip(past, presents[last], strict=True)
            )
        return DecoderOutput(out[0], out[1], presents, 1)

    def prefill(
        self,
        embeds: np.ndarray,
        position_ids: np.ndarray,
        visual_mask: np.ndarray,
        deepstack: np.ndarray,
        past: KV | None = None,
        calls: int | None = None,
    ) -> DecoderOutput:
        """The n tokens after the KV `past` (None: a full prefill), in `calls` equal calls
        (default: as many as `chunk` asks); the output is the last call's, with the KV of every
        token. Each call attends to the KV of the ones before, so the result is exact."""
        n = embeds.shape[0]
        if calls is None:
            calls = 1 if self.chunk <= 0 else -(-n // self.chunk)
        bounds = [round(i * n / calls) for i in range(calls + 1)]  # equal: no short last call
        v0, runs = 0, 0
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            v1 = v0 + int(visual_mask[a:b].sum())
            out = self.run(
                self.feeds(
                    embeds[a:b], position_ids[:, a:b], visual_mask[a:b], deepstack[:, v0:v1], past
                )
            )
            past, v0, runs = out.presents, v1, runs + 1
        return out._replace(runs=runs)

    def one_token(self, embed: np.ndarray, position: int, past: KV) -> DecoderOutput:
        return self.run(self.token_feeds(embed, position, past))

    # -- in place (GroupQueryAttention graphs) -------------------------------------------------
    def prefill_in(
        self,
        arena: KVArena,
        embeds: np.ndarray,
        position_ids: np.ndarray,
        visual_mask: np.ndarray,
        deepstack: np.ndarray,
        calls: int | None = None,
    ) -> DecoderOutput:
        """``prefill`` after the arena's ``length`` tokens, writing the new tokens' KV into it
        (``length`` grows by n); ``presents`` are the arena's views."""
        n = embeds.shape[0]
        arena.ensure(arena.length + n)
        if calls is None:
            calls = 1 if self.chunk <= 0 else -(-n // self.chunk)
        bounds = [round(i * n / calls) for i in range(calls + 1)]
        v0, runs = 0, 0
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            v1 = v0 + int(visual_mask[a:b].sum())
            feeds = self.feeds(
                embeds[a:b], position_ids[:, a:b], visual_mask[a:b], deepstack[:, v0:v1]
            )
            feeds["attention_mask"] = np.ones((1, arena.length + b - a), dtype=np.int64)
            logits, hidden = self._run_in(feeds, arena)
            arena.length += b - a
            v0, runs = v1, runs + 1
        return DecoderOutput(logits, hidden, arena.views(), runs)

    def one_token_in(self, arena: KVArena, embed: np.ndarray, position: int) -> DecoderOutput:
        positions = np.full((3, 1), position, dtype=np.int64)
        return self.prefill_in(arena, embed, positions, np.zeros(1, bool), self.no_deepstack())

    def _run_in(self, feeds: dict[str, Any], arena: KVArena) -> tuple[np.ndarray, np.ndarray]:
        """One run with every GroupQueryAttention layer's past input and present output bound to
        the arena's buffers (the same memory: GroupQueryAttention's shared-buffer mode). The
        exporter's last layer (its one query sees every key) reads its buffer as it is when
        in-place, a contiguous copy of its past when eager; either way its new tokens' KV is
        copied into the arena."""
        import onnxruntime as ort

        binding = self.session.io_binding()
        binding.bind_output("action_logits", "cpu")  # first: get_outputs() keeps bind order
        binding.bind_output("last_hidden_state", "cpu")
        for name, value in feeds.items():
            if not name.startswith(PAST_PREFIX):  # the empty pasts feeds() adds
                binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(value))
        copied, bound = [], 2  # (layer, index of its present key in get_outputs())
        last = self.num_layers - 1
        for i, (k, v) in enumerate(arena._ort):
            if i in self.shared_layers:
                for name, value in zip(past_names(i), (k, v), strict=True):
                    binding.bind_ortvalue_input(name, value)
                for name, value in zip(present_names(i), (k, v), strict=True):
                    binding.bind_ortvalue_output(name, value)
            elif i == last and self.last_in_place:  # the whole buffer, read as it is
                for name, value in zip(past_names(i), (k, v), strict=True):
                    binding.bind_ortvalue_input(name, value)
                for name in present_names(i):
                    binding.bind_output(name, "cpu")
                copied.append((i, bound))
            else:
                for name, buf in zip(past_names(i), arena.buffers[i], strict=True):
                    past = np.ascontiguousarray(buf[:, :, : arena.length])
                    binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(past))
                for name in present_names(i):
                    binding.bind_output(name, "cpu")
                copied.append((i, bound))
            bound += 2
        self.session.run_with_iobinding(binding)
        out = binding.get_outputs()
        n = arena.length
        for i, j in copied:
            key, value = out[j].numpy(), out[j + 1].numpy()
            skip = 0 if i == last and self.last_in_place else n  # that one's are the new only
            arena.put(i, n, key[:, :, skip:], value[:, :, skip:])
        return out[0].numpy(), out[1].numpy()

    def _run(self, feeds: dict[str, Any]) -> list[Any]:
        return self.session.run(self.outputs, feeds)

    def _run_bound(self, feeds: dict[str, Any]) -> list[Any]:
        """IO binding: onnxruntime allocates the outputs on the provider's device.

        The present KV comes back to the host because the next step truncates it to the reused
        prefix and onnxruntime's Python API has no device-side slice of an OrtValue; on a Jetson
        (unified memory) that copy is cheap, on a discrete GPU it is one KV transfer per step
        (docs/architecture.md, "Known limits").
        """
        import onnxruntime as ort

        gpu = ("CUDAExecutionProvider", "TensorrtExecutionProvider")
        device = "cuda" if self.providers[0] in gpu else "cpu"
        binding = self.session.io_binding()
        for name, value in feeds.items():
            if not isinstance(value, ort.OrtValue):
                value = ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(value), device, 0)
            binding.bind_ortvalue_input(name, value)
        binding.bind_output("action_logits", "cpu")
        binding.bind_output("last_hidden_state", "cpu")
        for name in self.outputs[2:]:
            binding.bind_output(name, device)
        self.session.run_with_iobinding(binding)
        return [o.numpy() for o in binding.get_outputs()]
