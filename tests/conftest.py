import os

# Tests compare float32 JAX against float64 references; keep JAX on CPU and quiet.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
