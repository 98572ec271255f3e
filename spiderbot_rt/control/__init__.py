"""Control: the mjlab policy contract and ONNX runtime, observations, the safety layer, the 50 Hz loop."""
