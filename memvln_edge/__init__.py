"""memvln-edge: run a MemVLN navigation policy on an edge device.

This package is the runtime side: it imports numpy, pillow and tokenizers (and onnxruntime when a
bundle is loaded), never torch or transformers. The torch reference policy lives in
``memvln_edge.reference`` and is imported only when asked for.
"""

__version__ = "0.1.0"
