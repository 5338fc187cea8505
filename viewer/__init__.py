"""The viewer: a moderngl renderer of the vertex stream, in a window or headless (EGL)."""
