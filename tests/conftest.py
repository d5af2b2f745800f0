"""One JAX compilation cache for the whole test session, in a directory of its own: the many tests
that compile the same small programs (and the `mobody` subprocesses they start, which inherit
`$MOBODY_COMPILE_CACHE`) compile each once. A cached program is the same executable, so no test
result depends on it; `tests/test_compile_cache.py` tests the cache itself."""

from __future__ import annotations

import os
import shutil
import tempfile

import jax

from mobody import compile_cache

_PREFIX = "mobody-test-compile-"
_INHERITED = os.environ.get(compile_cache.ENV, "")
# pytest-xdist's workers share the cache of the process that started them (they inherit its
# environment): a program one worker compiled, the other loads
if os.environ.get("PYTEST_XDIST_WORKER") and os.path.basename(_INHERITED).startswith(_PREFIX):
    _SESSION_CACHE = _INHERITED
else:
    _SESSION_CACHE = tempfile.mkdtemp(prefix=_PREFIX)
# every program (tiny networks compile fast, and there are thousands of them), and no size cap:
# JAX's eviction reads every entry on each write (0.15 s at 1,000 entries, 0.46 s at 5,000)
SETTINGS = {"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_COMPILATION_CACHE_MAX_SIZE": "-1"}
os.environ.update({compile_cache.ENV: _SESSION_CACHE, **SETTINGS})  # the `mobody` subprocesses
compile_cache.enable()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # this process read its flags already
jax.config.update("jax_compilation_cache_max_size", -1)


def pytest_sessionfinish(session):
    """The cache is removed by the process that made it (not by a worker, whose sibling may
    still be compiling into it)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        shutil.rmtree(_SESSION_CACHE, ignore_errors=True)
