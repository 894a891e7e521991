"""tools/gpu (issue 15): the wheel's parts, node placement from onnxruntime's profiler, the report.

Pure logic only, on small fake files and a two-node graph; the check itself is rehearsed with
`python3 -m tools.gpu.check --provider cpu --out DIR --small` (tools/gpu/README.md), not here.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest

from tools.gpu import gpuparts, gpuprobe, gpureport

ROOT = Path(__file__).resolve().parents[1]

MiB = 2**20


def _manifest(tmp_path: Path, size: int = 4500, max_part: int = 1000) -> tuple[dict, Path, bytes]:
    data = bytes((i * 7 + 3) % 251 for i in range(size))
    wheel = tmp_path / "fake-1.0-cp312-cp312-manylinux_2_28_x86_64.whl"
    wheel.write_bytes(data)
    parts_dir = tmp_path / "parts"
    parts = gpuparts.split_file(wheel, parts_dir, max_part)
    manifest = {
        "kind": gpuparts.MANIFEST_KIND,
        "wheel": wheel.name,
        "size": size,
        "sha256": hashlib.sha256(data).hexdigest(),
        "parts": parts,
    }
    return manifest, parts_dir, data


def test_split_makes_the_fewest_equal_parts_and_join_restores_the_bytes(tmp_path):
    manifest, parts_dir, data = _manifest(tmp_path)
    parts = manifest["parts"]
    assert [p["name"].rsplit(".", 1)[1] for p in parts] == [f"part{i}of5" for i in range(1, 6)]
    assert [p["size"] for p in parts] == [900] * 5  # 4500 / 5, not 1000 x 4 + 500
    for p in parts:
        assert hashlib.sha256((parts_dir / p["name"]).read_bytes()).hexdigest() == p["sha256"]
    out = gpuparts.join_parts(manifest, [parts_dir], tmp_path / "joined")
    assert out.read_bytes() == data and out.name == manifest["wheel"]


def test_join_names_a_missing_or_altered_part_and_writes_nothing(tmp_path):
    manifest, parts_dir, _ = _manifest(tmp_path)
    (parts_dir / manifest["parts"][1]["name"]).unlink()
    third = parts_dir / manifest["parts"][2]["name"]
    third.write_bytes(b"x" + third.read_bytes()[1:])  # same size, one byte changed
    with pytest.raises(gpuparts.PartsError, match=r"2 of 5 wheel parts .*part2of5, .*part3of5"):
        gpuparts.join_parts(manifest, [parts_dir], tmp_path / "joined")
    assert not (tmp_path / "joined" / manifest["wheel"]).exists()


def test_join_refuses_parts_whose_whole_does_not_match(tmp_path):
    manifest, parts_dir, _ = _manifest(tmp_path)
    manifest["sha256"] = "0" * 64
    with pytest.raises(gpuparts.PartsError, match="expected 0000"):
        gpuparts.join_parts(manifest, [parts_dir], tmp_path / "joined")
    assert list((tmp_path / "joined").iterdir()) == []


def test_stash_keeps_parts_across_calls_and_join_reads_the_stash(tmp_path):
    """Each device call carries one part; the stash outside the repository accumulates them."""
    manifest, parts_dir, data = _manifest(tmp_path)
    stash = tmp_path / "stash"
    carried = tmp_path / "carried"
    for i, part in enumerate(manifest["parts"]):
        carried.mkdir(exist_ok=True)
        for old in carried.iterdir():
            old.unlink()
        (carried / part["name"]).write_bytes((parts_dir / part["name"]).read_bytes())
        status = gpuparts.stash_parts(manifest, [carried], stash)
        assert len(status["stashed"]) == i + 1 and len(status["missing"]) == 4 - i
    assert gpuparts.join_parts(manifest, [stash], tmp_path / "w").read_bytes() == data


def test_part_limit_fits_one_call_beside_the_tree():
    assert gpuparts.part_limit(8 * MiB) == 52 * MiB  # 64 - 8 - 4 margin
    assert gpuparts.part_limit(0) == 60 * MiB  # the cap
    with pytest.raises(gpuparts.PartsError, match="working tree is 60.0 MiB"):
        gpuparts.part_limit(60 * MiB)


def test_read_manifest_refuses_other_json(tmp_path):
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps({"kind": "bundle"}))
    with pytest.raises(gpuparts.PartsError, match="not a wheel-parts manifest"):
        gpuparts.read_manifest(path)
    with pytest.raises(gpuparts.PartsError, match="cannot be read"):
        gpuparts.read_manifest(tmp_path / "absent.json")


def test_cuda_major_from_requires_dist():
    reqs = ["numpy>=1.21.6", 'nvidia-cuda-runtime~=13.0; extra == "cuda"']
    assert gpuparts.cuda_major(reqs) == 13
    assert gpuparts.cuda_major(["numpy"]) is None


def test_device_steps_one_call_per_part_and_the_check_in_the_last(tmp_path):
    manifest, _, _ = _manifest(tmp_path)
    text = gpuparts.device_steps(manifest, "gpu-wheel", 8 * MiB)
    calls = [line for line in text.splitlines() if line[:2] in {f"{i}." for i in range(1, 10)}]
    assert len(calls) == 5
    for i, call in enumerate(calls, 1):
        assert f'"gpu-wheel/{manifest["parts"][i - 1]["name"]}"' in call
        assert '"gpu-wheel/manifest.json"' in call
    assert all("--stash" in c for c in calls[:-1]) and "--out $OUT" in calls[-1]
    assert "--build-in-background" in calls[0]  # the exports run while the parts travel
    assert not any("--build-in-background" in c for c in calls[1:])


# -- placement --------------------------------------------------------------------------------


def _probe_graph(path: Path) -> None:
    import numpy as np
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 4])
    w = helper.make_tensor("w", TensorProto.FLOAT, [4, 4], np.eye(4, dtype=np.float32).flatten())
    nodes = [
        helper.make_node("MatMul", ["x", "w"], ["h"], name="/p/MatMul"),
        helper.make_node("Relu", ["h"], ["y"], name="/p/Relu"),
    ]
    graph = helper.make_graph(nodes, "p", [x], [y], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    onnx.save(model, str(path))


def test_profiled_sessions_read_each_node_provider_from_onnxruntime(tmp_path):
    """The real profiler's events (CPU provider): both nodes found, with their op types; the
    runtime's own make_session is what gets profiled."""
    import numpy as np
    import onnxruntime as ort

    from memvln_edge.runtime.sessions import SessionConfig, make_session

    _probe_graph(tmp_path / "probe.onnx")
    with gpuprobe.ProfiledSessions(tmp_path / "prof") as prof:
        sess = make_session(tmp_path / "probe.onnx", SessionConfig(graph_optimization="disable"))
        sess.run(None, {"x": np.ones((2, 4), np.float32)})
    assert ort.InferenceSession is prof._orig  # restored
    g = prof.finish()["probe"]
    assert g["session_providers"] == ["CPUExecutionProvider"]
    assert g["nodes"] == {"CPUExecutionProvider": 2}
    assert g["cpu_ops"] == {"MatMul": 1, "Relu": 1} and g["heavy_cpu_ops"] == {"MatMul": 1}
    assert g["cpu_kernel_share"] == 1.0
    assert gpuprobe.placement_verdict({"probe": g}, gpu=False) == []
    assert gpuprobe.placement_verdict({"probe": g}, gpu=True) == [
        "probe: CPU fallback on the decision path: MatMul x1",
        "probe: no node ran on a GPU provider",
    ]


def _event(node: str, op: str, provider: str, dur: int = 10) -> dict:
    return {
        "cat": "Node",
        "name": f"{node}_kernel_time",
        "dur": dur,
        "args": {"op_name": op, "provider": provider},
    }


def test_placement_counts_nodes_once_across_runs_and_flags_heavy_cpu_ops():
    cuda, cpu = "CUDAExecutionProvider", "CPUExecutionProvider"
    run = [
        _event("/l0/MatMulNBits", "MatMulNBits", cuda, 30),
        _event("/l0/attn/GroupQueryAttention", "GroupQueryAttention", cpu, 50),
        _event("Memcpy_token_1", "MemcpyToHost", cuda, 5),
        _event("/shape/Gather", "Gather", cpu, 1),
        {"cat": "Session", "name": "model_run", "dur": 999, "args": {}},
        {"cat": "Node", "name": "/l0/MatMulNBits_fence_before", "dur": 0, "args": {}},
    ]
    g = gpuprobe.placement(run + run)  # two runs: nodes once, time twice
    assert g["nodes"] == {cpu: 2, cuda: 2}
    assert g["kernel_ms"] == {cpu: 0.102, cuda: 0.07}
    assert g["heavy_cpu_ops"] == {"GroupQueryAttention": 1}
    assert g["cpu_ops"] == {"Gather": 1, "GroupQueryAttention": 1}
    assert g["memcpy_nodes"] == 1
    assert math.isclose(g["cpu_kernel_share"], 102 / 172)
    g["session_providers"] = [cuda, cpu]
    assert gpuprobe.placement_verdict({"decoder": g}, gpu=True) == [
        "decoder: CPU fallback on the decision path: GroupQueryAttention x1"
    ]


def test_nvidia_smi_parsing():
    apps = "1234, 5120\n999, 77\n"
    assert gpuprobe.parse_smi_apps(apps, 999) == 77.0
    assert gpuprobe.parse_smi_apps(apps, 42) is None
    assert gpuprobe.parse_smi_used("81559\n") == 81559.0
    assert gpuprobe.parse_smi_used("[N/A]\n") is None


def test_nvidia_lib_dirs_finds_the_pip_packages_libraries(tmp_path):
    for d in ("nvidia/cu13/lib", "nvidia/cudnn/lib", "nvidia/empty/lib"):
        (tmp_path / d).mkdir(parents=True)
    (tmp_path / "nvidia/cu13/lib/libcudart.so.13").write_bytes(b"")
    (tmp_path / "nvidia/cudnn/lib/libcudnn.so.9").write_bytes(b"")
    assert gpuprobe.nvidia_lib_dirs([str(tmp_path), str(tmp_path / "absent")]) == [
        str(tmp_path / "nvidia/cu13/lib"),
        str(tmp_path / "nvidia/cudnn/lib"),
    ]


# -- report -----------------------------------------------------------------------------------


def _run(sps: float, actions: list[int], logits: list[list[float]], **extra) -> dict:
    lat = {"vision_immediate": 5.0, "vision_long": 2.0, "decoder": 10.0, "assemble": 1.0}
    lat["total"] = 1000.0 / sps
    return {
        "steps_per_s": sps,
        "latency_ms_mean": lat,
        "actions": actions,
        "logits": logits,
        **extra,
    }


def test_summarise_compares_every_bundle_with_its_reference():
    ref_logits = [[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]
    near = [[1.0, 2.0, 3.1], [3.0, 2.0, 1.0]]
    results = {
        "models": {
            "bench": {
                "runs": {
                    "reference-fp16-sdpa": _run(10.0, [2, 0], ref_logits),
                    "onnx-fp16-reuse": _run(40.0, [2, 0], ref_logits),
                    "onnx-int4-reuse": _run(25.0, [2, 1], near),
                    "onnx-broken": {"error": "exit 1: boom"},
                }
            }
        }
    }
    runs = gpureport.summarise(results)["models"]["bench"]["runs"]
    assert runs["onnx-fp16-reuse"]["speedup_vs_reference"] == 4.0
    assert runs["onnx-fp16-reuse"]["action_logit_sqnr_db"] == math.inf
    assert runs["onnx-int4-reuse"]["agreement_with_reference"] == 0.5
    assert math.isclose(runs["onnx-int4-reuse"]["action_logit_sqnr_db"], 10 * math.log10(28 / 0.01))
    assert runs["reference-fp16-sdpa"]["host_ms"] == pytest.approx(100.0 - 17.0)
    assert "speedup_vs_reference" not in runs["reference-fp16-sdpa"]
    assert gpureport.sqnr_db(ref_logits, ref_logits[:1]) is None


def test_write_reports_json_and_markdown(tmp_path):
    results = {
        "provider": "cuda",
        "preflight": {"onnxruntime": "1.31.1", "gpu": {"name": "NVIDIA H100 80GB HBM3"}},
        "errors": ["2b onnx-int4-reuse: timed out"],
        "skipped": ["4b measurements: over --budget-s 450"],
        "models": {
            "bench": {
                "checkpoint": {"text_layers": 6},
                "exports": {"fp16": {"seconds": 3.0, "mb": 60.0}},
                "runs": {
                    "reference-fp16-sdpa": _run(
                        10.0, [1], [[1.0, 0.0]], torch_max_allocated_mb=900.0
                    ),
                    "onnx-fp16-reuse": _run(
                        40.0,
                        [1],
                        [[1.0, 0.0]],
                        gpu_memory={"process_mb": 1200.0},
                        fast_action={
                            "fast_action_ms": 25.0,
                            "generate_ms": {"1": 26.0, "5": 80.0, "10": 150.0},
                            "fast_action_speedup": 6.0,
                        },
                    ),
                },
                "placement": {
                    "fp16": {
                        "graphs": {
                            "decoder": {
                                "session_providers": [
                                    "CUDAExecutionProvider",
                                    "CPUExecutionProvider",
                                ],
                                "nodes": {"CUDAExecutionProvider": 300, "CPUExecutionProvider": 4},
                                "cpu_ops": {"Shape": 4},
                                "heavy_cpu_ops": {},
                                "memcpy_nodes": 2,
                                "cpu_kernel_share": 0.01,
                            }
                        },
                        "warnings": [],
                    }
                },
            }
        },
    }
    ref = results["models"]["bench"]["runs"]["reference-fp16-sdpa"]
    ref["latency_ms_mean"] = {"vision": 7.0, "decoder": 10.0, "total": 100.0}  # one vision call
    js, md = gpureport.write_reports(results, tmp_path / "out")
    data = json.loads(js.read_text())
    assert data["models"]["bench"]["runs"]["onnx-fp16-reuse"]["action_logit_sqnr_db"] == "inf"
    text = md.read_text()
    assert "| onnx-fp16-reuse | 40.00 | 4.00 | 5.0 / - / 2.0 | 10.0 | 8.0 | 25.0 |" in text
    assert "| onnx-fp16-reuse | 25.0 | 26.0 | 80.0 | 150.0 | 6.00 |" in text
    assert "| fp16 | decoder | CUDA, CPU | CUDA 300, CPU 4 | none | Shape 4 | 2 | 0.010 |" in text
    assert "| reference-fp16-sdpa | 10.00 | - | 7.0 (all tiers) | 10.0 | 83.0 | 100.0 |" in text
    assert "torch peak 900" in text and "process 1200" in text
    assert "**error**: 2b onnx-int4-reuse: timed out" in text
    assert "skipped: 4b measurements" in text


# -- install paths (issue 15 item 4) ------------------------------------------------------------

TRT, CUDA, CPU = "TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"


def test_install_hint_is_none_when_every_requested_provider_is_there():
    from memvln_edge.runtime.install_hint import install_hint

    assert install_hint([CUDA, CPU], [TRT, CUDA, CPU]) is None
    assert install_hint([CPU], [CPU]) is None


@pytest.mark.parametrize(
    ("system", "machine", "jetson", "expected"),
    [
        ("Linux", "x86_64", False, "pip install 'memvln-edge[gpu]'"),
        ("Windows", "AMD64", False, "pip install 'memvln-edge[gpu]'"),
        ("Linux", "aarch64", True, "on this Jetson replace onnxruntime"),
        ("Linux", "aarch64", False, "on a Jetson (Linux aarch64)"),
        ("Darwin", "arm64", False, "runs the CPU provider only"),
    ],
)
def test_install_hint_names_what_to_install_on_each_platform(system, machine, jetson, expected):
    from memvln_edge.runtime.install_hint import install_hint

    hint = install_hint([TRT, CUDA, CPU], ["AzureExecutionProvider", CPU], system, machine, jetson)
    assert hint.startswith("this onnxruntime has no TensorRT, CUDA provider (found: Azure, CPU)")
    assert expected in hint
    if machine == "aarch64":
        assert "PyPI has no aarch64 onnxruntime-gpu" in hint and "jetson-ai-lab" in hint


def test_install_hint_when_only_tensorrt_is_missing():
    from memvln_edge.runtime.install_hint import install_hint

    hint = install_hint([TRT, CUDA, CPU], [CUDA, CPU], "Linux", "x86_64", False)
    assert (
        "no TensorRT provider (found: CUDA, CPU)" in hint and "CUDA provider runs instead" in hint
    )


def test_gpu_extra_resolves_to_nothing_where_pypi_has_no_onnxruntime_gpu():
    import tomllib
    from packaging.requirements import Requirement

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    (gpu,) = (Requirement(r) for r in extras["gpu"])
    assert gpu.name == "onnxruntime-gpu"
    wanted = {
        ("linux", "x86_64"): True,
        ("win32", "AMD64"): True,
        ("linux", "aarch64"): False,  # a Jetson: NVIDIA's wheel instead (docs/install.md)
        ("darwin", "arm64"): False,
        ("darwin", "x86_64"): False,
    }
    for (plat, machine), want in wanted.items():
        env = {"sys_platform": plat, "platform_machine": machine}
        assert gpu.marker.evaluate(env) is want, (plat, machine)
    assert all(Requirement(r).marker is None for r in extras["cpu"])  # CPU wheels exist everywhere
