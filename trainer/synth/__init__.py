"""The synthetic actor: face model, albedo, renderer, performances and the actor_dir generator.

The embedded default for the demo, the tests and every accuracy figure (no real capture data ships).
Must never import torch; GL (moderngl, headless EGL) only inside trainer.synth.render.
"""
