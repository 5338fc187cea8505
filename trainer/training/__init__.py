"""Training side of the trainer: networks, dataset and augmentation, the loop, evaluation, export.

The only package of ours that imports torch. Commands live in `trainer.training.cli`.
"""
