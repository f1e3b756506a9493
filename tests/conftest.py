import os
import tempfile

# Tests compare float32 JAX against float64 references; keep JAX on CPU and quiet.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One compile per program for the whole session: many tests build the same tiny trainer,
# and XLA's persistent cache (a fresh folder per session, inherited by the CLI tests'
# subprocesses) turns each later compile of an identical program into a load. A hit runs
# the same executable, so no number changes.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="jaxcsdac-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# LLVM's optimizations off: the tests' programs compile in about half the time and compute
# the same operations (XLA's own graph passes, fusion included, still run); every test
# compares programs built under the same flags, which the CLI tests' subprocesses inherit.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_backend_optimization_level=0").strip()
# XLA:CPU logs an error-level line on every cache load about tuning flags of the host it
# compiled on (the same host): not a problem, and not something a test reads.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
