"""The trainer: actor_dir readers, the synthetic actor, training, evaluation and ONNX export.

Importing this package (or trainer.actordir / trainer.synth) must never import torch: the live
nodes reuse the actor_dir readers and point-cache writers. Torch lives in trainer.training only.
"""
