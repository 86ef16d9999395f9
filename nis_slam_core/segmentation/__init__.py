"""2-D semantic segmentation: ONNX inference and the project's own small model."""
