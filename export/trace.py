"""torch -> ONNX for one part (memvln_export.parts); the graph I/O contract is memvln_edge.bundle.graph_io.

Uses the dynamo-based `torch.onnx.export` (torch.export + onnxscript). Example inputs have every
dynamic dim >= 2 and distinct tensors (torch.export specialises dims of size 0/1 and aliases equal
tensor objects); the exported graph still serves P = 0 and L = 1, which export/validate.py checks.
After export every node is renamed to a path-style name from its module scope
(`/layers.0/self_attn/q_proj/MatMul`), which quantisation uses to select or keep layers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import inspect
import logging
import os
import re
import shutil
import sys
import tempfile
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from memvln_edge import bundle as B

OPSET = 18


@dataclass(frozen=True)
class TracedGraph:
    name: str
    file: str
    kind: str
    inputs: tuple[B.TensorSpec, ...]
    outputs: tuple[B.TensorSpec, ...]
    external_data: bool


# MEMVLN_TRACE_CACHE=DIR: keep every traced part in DIR under a digest of all that decides
# its graph (below), and copy it from there when the same part is traced again: a second
# export of one checkpoint at another precision skips the vision tower's tracing and, without
# SmoothQuant folding, the decoder's. Unset (the default), nothing is kept.
TRACE_CACHE_ENV = "MEMVLN_TRACE_CACHE"


def _export(
    module: torch.nn.Module,
    args: tuple,
    dynamic_shapes: tuple,
    inputs,
    outputs,
    path: Path,
    external: bool = True,
) -> bool:
    cache = os.environ.get(TRACE_CACHE_ENV)
    if not cache:
        return _trace(module, args, dynamic_shapes, inputs, outputs, path, external)
    try:
        key = part_digest(module, args, dynamic_shapes, inputs, outputs, path.name, external)
        entry = Path(cache) / key
        # the graph, and its external data where the trace wrote any
        files = [path.name] + ([path.name + ".data"] if external else [])
        if (entry / path.name).is_file():
            for f in files:
                if (entry / f).is_file():
                    shutil.copyfile(entry / f, path.parent / f)
            return external
    except OSError:  # a cache that cannot be read: trace as without one
        return _trace(module, args, dynamic_shapes, inputs, outputs, path, external)
    _trace(module, args, dynamic_shapes, inputs, outputs, path, external)
    staging = None
    try:
        Path(cache).mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=cache))
        for f in files:
            if (path.parent / f).is_file():
                shutil.copyfile(path.parent / f, staging / f)
        staging.rename(entry)  # atomic: another export may have put the same entry there
    except OSError:  # that, or a cache that cannot be written: this export goes on without it
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
    return external


def part_digest(module, args, dynamic_shapes, inputs, outputs, name: str, external: bool) -> str:
    """sha256 over what decides a traced part: every submodule's class and plain attributes,
    every parameter and buffer (name, dtype, shape, bytes), the example inputs' dtypes and
    shapes and their dynamic dims, the I/O contract, the file name (its external data's
    location is written inside), the exporter's packages' versions and this package's source.
    A value of a kind it cannot hash by content (a closure, a bound method, a module with
    hooks, an object with its own repr) makes the digest unique: a miss, never a wrong hit.
    What it cannot see: a function of export/ replaced at run time (monkeypatched); run such
    an export without the cache."""
    h = hashlib.sha256()

    def put(*items) -> None:
        for item in items:
            h.update(repr(item).encode())
            h.update(b"\0")

    def unique() -> None:
        h.update(os.urandom(16))

    def tensor(t: torch.Tensor) -> None:
        t = t.detach().cpu().contiguous()
        put(str(t.dtype), tuple(t.shape))
        if t.numel():  # the tensor's own buffer: no copy of a large layer's weights
            h.update(t.view(-1).view(torch.uint8).numpy())

    def value(v, depth: int = 0) -> None:
        if depth > 6:
            unique()
        elif v is None or isinstance(v, (bool, int, float, str, bytes, torch.dtype)):
            put(type(v).__name__, v)
        elif isinstance(v, torch.Tensor):
            tensor(v)
        elif isinstance(v, np.ndarray):
            tensor(torch.from_numpy(np.ascontiguousarray(v)))
        elif isinstance(v, (list, tuple)):
            put(type(v).__name__, len(v))
            for x in v:
                value(x, depth + 1)
        elif isinstance(v, dict):
            put("dict", len(v))
            for k in sorted(v, key=repr):
                value(k, depth + 1)
                value(v[k], depth + 1)
        elif inspect.isclass(v):
            put(v.__module__, v.__qualname__)
        elif inspect.isfunction(v) and not v.__closure__:  # no captured values
            code = v.__code__
            put(v.__module__, v.__qualname__, code.co_code, code.co_consts, v.__defaults__)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            put(type(v).__module__, type(v).__qualname__)
            for f in dataclasses.fields(v):
                put(f.name)
                value(getattr(v, f.name), depth + 1)
        elif type(v).__repr__ is object.__repr__ and hasattr(v, "__dict__"):
            # a plain helper object (an attention strategy, say): its class and attributes,
            # not its address (a bound method or a partial has a repr of its own: a miss)
            put(type(v).__module__, type(v).__qualname__)
            for k in sorted(vars(v)):
                put(k)
                value(vars(v)[k], depth + 1)
        else:
            unique()

    put(_versions(), name, external, _source_digest())
    for mod_name, mod in module.named_modules(remove_duplicate=False):
        put(mod_name, type(mod).__module__, type(mod).__qualname__)
        hooks = [getattr(mod, k) for k in vars(mod) if k.startswith("_") and "hook" in k]
        if any(hooks):
            unique()
        for k in sorted(vars(mod)):
            if not k.startswith("_"):
                put(k)
                value(vars(mod)[k])
    for n, t in [*module.named_parameters(remove_duplicate=False),
                 *module.named_buffers(remove_duplicate=False)]:  # fmt: skip
        put(n)
        tensor(t)
    for a, dims in zip(args, dynamic_shapes, strict=True):
        put(str(a.dtype), tuple(a.shape), sorted((k, repr(d)) for k, d in (dims or {}).items()))
    put(list(inputs), list(outputs))
    return h.hexdigest()


@functools.cache
def _versions() -> tuple:
    """Python's and the exporter's packages' versions (torch, onnxscript, onnx_ir, onnx)."""
    from importlib.metadata import PackageNotFoundError, version

    found = [sys.version]
    for pkg in ("torch", "onnxscript", "onnx-ir", "onnx"):
        try:
            found.append(f"{pkg}=={version(pkg)}")
        except PackageNotFoundError:
            found.append(f"{pkg} absent")
    return tuple(found)


@functools.cache
def _source_digest() -> str:
    """sha256 of this package's sources (what traces a part and the modules it traces)."""
    h = hashlib.sha256()
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()


def _trace(
    module: torch.nn.Module,
    args: tuple,
    dynamic_shapes: tuple,
    inputs,
    outputs,
    path: Path,
    external: bool = True,
) -> bool:
    with warnings.catch_warnings(), torch.no_grad(), quiet_loggers():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            args,
            None,
            input_names=[t.name for t in inputs],
            output_names=[t.name for t in outputs],
            dynamic_shapes=dynamic_shapes,
            opset_version=OPSET,
            dynamo=True,
            verbose=False,
        )
    rename_nodes(program.model.graph)
    for node in program.model.graph:  # the exporter's debug record of each node (its FX node,
        node.metadata_props.clear()  # Python stack with local paths): a third of a graph's proto
    _name_dims(program.model.graph, inputs, outputs)
    if external:  # every weight outside the proto (stitch appends them to the bundle's file)
        import onnx_ir as ir

        ir.save(
            program.model, str(path), external_data=path.name + ".data", size_threshold_bytes=1024
        )
    else:
        program.save(str(path), external_data=False)
    del program
    return external


@contextlib.contextmanager
def quiet_loggers(names: tuple[str, ...] = ("torch.onnx", "onnxscript", "onnx_ir")):
    """Raise these loggers to ERROR for the block: the exporter and onnxruntime's quantisers log
    per-pass / per-node INFO lines (and advice) that would bury our progress lines on stderr."""
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _name_dims(graph, inputs, outputs) -> None:
    """Graph I/O shapes carry the contract's dim names ("batch", "past", ...), not s17."""
    import onnx_ir as ir

    for values, specs in ((graph.inputs, inputs), (graph.outputs, outputs)):
        for value, spec in zip(values, specs, strict=True):
            value.shape = ir.Shape(list(spec.shape))


def rename_nodes(graph) -> None:
    """Path-style node names from the exporter's module scopes: /<scope>/<OpType>[_k]."""
    seen: Counter[str] = Counter()
    for node in graph:
        scopes = node.metadata_props.get("pkg.torch.onnx.name_scopes", "")
        parts = [s.strip(" '") for s in scopes.strip("[]").split(",") if s.strip(" '")]
        # name_scopes are cumulative ("layers.0", "layers.0.q_proj", "linear"): keep the last
        # module path and drop the trailing aten op name.
        module_path = parts[-2] if len(parts) >= 2 else ""
        base = "/" + re.sub(r"\.(?!\d)", "/", module_path) if module_path else ""
        name = f"{base}/{node.op_type}"
        seen[name] += 1
        node.name = name if seen[name] == 1 else f"{name}_{seen[name] - 1}"
