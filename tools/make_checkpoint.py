"""Write a random MemVLN checkpoint: memvln_export.make_checkpoint (its docstring has the usage)."""

from memvln_export.make_checkpoint import main

if __name__ == "__main__":
    raise SystemExit(main())
