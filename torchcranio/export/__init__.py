"""Deployment: ONNX export of model layers and an onnxruntime runner."""

from torchcranio.export.onnx import OnnxModel, export_model_file, to_onnx

__all__ = ["to_onnx", "OnnxModel", "export_model_file"]
