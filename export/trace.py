"""torch -> ONNX for one part (memvln_export.parts); the graph I/O contract is memvln_edge.bundle.graph_io.

Uses the dynamo-based `torch.onnx.export` (torch.export + onnxscript). Example inputs have every
dynamic dim >= 2 and distinct tensors (torch.export specialises dims of size 0/1 and aliases equal
tensor objects); the exported graph still serves P = 0 and L = 1, which export/validate.py checks.
After export every node is renamed to a path-style name from its module scope
(`/layers.0/self_attn/q_proj/MatMul`), which quantisation uses to select or keep layers.
"""

from __future__ import annotations

import contextlib
import logging
import re
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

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


def _export(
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
