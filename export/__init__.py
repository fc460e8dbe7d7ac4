"""Training side of pishgu-edge: the torch model, data batching, training, ONNX export."""
