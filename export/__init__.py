"""Checkpoint -> ONNX model directory, and export parity (torch vs the torch-free runtime)."""

from .exporter import OPSET, ExportError, export_model
from .parity import ParityReport, check_parity

__all__ = ["OPSET", "ExportError", "ParityReport", "check_parity", "export_model"]
