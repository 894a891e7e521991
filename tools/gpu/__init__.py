"""The GPU check kit (tools/gpu/README.md): `python3 -m tools.gpu.check` from the repository root."""
