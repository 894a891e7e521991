"""On the GPU machine (and rehearsed here with --provider cpu --small): the CUDA provider measured.

    python3 -m tools.gpu.check --out DIR [--with-4b]
    python3 -m tools.gpu.check --provider cpu --out DIR --small

Run from the repository root. Logic and docs: tools/gpu/gpucheck.py.
"""

from tools.gpu.gpucheck import main

if __name__ == "__main__":
    raise SystemExit(main())
