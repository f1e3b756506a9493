import os
import shutil
import tempfile

from support import TEST_TIER_FLAG_NAMES, TEST_TIER_FLAGS

# Tests compare float32 JAX against float64 references; keep JAX on CPU and quiet.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One compile per program for the whole session: many tests build the same tiny trainer,
# and XLA's persistent cache (a fresh folder per session, inherited by pytest-xdist's
# workers and the CLI tests' subprocesses) turns each later compile of an identical program
# into a load. A hit runs the same executable, so no number changes.
_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxcsdac-xla-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# XLA:CPU logs an error-level line on every cache load about tuning flags of the host it
# compiled on (the same host): not a problem, and not something a test reads.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def pytest_configure(config):
    """Both tiers compile many small programs and run each briefly, so both flags trade run
    time for compile time: LLVM's optimizations off (about half the compile time; the same
    operations, XLA's own graph passes and fusion still run), and XLA:CPU's older
    elemental emitters instead of its MLIR fusion emitters (a TINY chunk program's backend
    compile 23 -> 10-16 s). Every test compares programs built under the same flags, which
    the CLI tests' subprocesses and the benchmarks' workers inherit; no test asserts a
    time. A flag the caller set in XLA_FLAGS is left as it is. Runs before any test module
    imports JAX."""
    flags = os.environ.get("XLA_FLAGS", "")
    for flag, name in zip(TEST_TIER_FLAGS, TEST_TIER_FLAG_NAMES, strict=True):
        if name not in flags:
            flags = f"{flags} {flag}".strip()
    os.environ["XLA_FLAGS"] = flags


def pytest_unconfigure(config):
    if _CACHE is not None:  # the session's own cache folder, not one the caller named
        shutil.rmtree(_CACHE, ignore_errors=True)
