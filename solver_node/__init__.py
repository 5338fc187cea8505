"""The solver node: runs the exported model.onnx with onnxruntime, online (latest frame) or batch.

Must never import torch.
"""
