"""ONNX export, int8 quantization, parity checks, map build and bundle writing."""
