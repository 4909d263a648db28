"""Dataset generation, training, ONNX export and evaluation of the super-resolution networks (torch only here)."""
