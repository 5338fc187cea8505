"""Shared fixtures. Tests stay fast: small presets of the real code paths."""

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
