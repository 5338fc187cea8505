"""Golden test vectors: message bytes every implementation of PROTOCOL.md must decode (or reject) alike.

`generate.py` writes them deterministically; README.md describes manifest.json. Nothing here may
depend on a clock, a random seed left unset, or the machine it runs on.
"""
