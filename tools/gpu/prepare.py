"""Here, before a GPU session: the onnxruntime-gpu wheel in parts, and the calls that move them.

    python3 -m tools.gpu.prepare [--dir gpu-wheel] [--version 1.31.1]

Run from the repository root. Logic and docs: tools/gpu/gpuparts.py.
"""

from tools.gpu.gpuparts import prepare_main

if __name__ == "__main__":
    raise SystemExit(prepare_main())
