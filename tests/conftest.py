import os

# Tests are CPU-only and must not grab a GPU if one happens to be present.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
