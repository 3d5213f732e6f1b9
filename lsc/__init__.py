"""lsc: an ONNX-centric compiler for DPU-class INT8 accelerators."""

__version__ = "0.1.0"
