"""The toy family's stages, one module each (the contract of stages/api.py)."""
