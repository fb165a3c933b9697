"""Training, ONNX export and parity: the only place torch lives (installed as ``deepmp_edge.export``)."""
