"""memvln_export: the export toolchain (torch -> ONNX -> quantised bundle). Needs torch."""
