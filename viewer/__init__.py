"""The viewer: a moderngl renderer of the vertex stream, in a window or headless (EGL).

Modules: `render` (MeshRenderer, OrbitView, project_to_pixels), `hud` (text, heat map, preview panel),
`client` (StreamClient: describe, latest-only subscription, status), `live` (LiveView: one picture per
tick), `window` (moderngl-window around LiveView), `strip` (cache strips and turntables), `cli`.
The package never imports torch or another node's code; it only reads caches, never writes them.
"""
