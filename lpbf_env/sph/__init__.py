"""The SPH plant (no Gymnasium here).

Numba's on-disk cache checks only the file that defines a cached function, not
the files of the functions it calls, so a kernel calling into a changed module
could load stale machine code. The cache therefore lives in a subdirectory named
after a fingerprint of this package's sources (under ``NUMBA_CACHE_DIR`` when it
is set, else under ``~/.cache/lpbf-gym/numba``): any change to a kernel file
starts a fresh cache.
"""

import hashlib
import os
from pathlib import Path


def _use_fingerprinted_cache() -> None:
    sources = sorted(Path(__file__).parent.glob("*.py"))
    fingerprint = hashlib.sha1(b"".join(p.read_bytes() for p in sources)).hexdigest()[:16]
    base = os.environ.get("NUMBA_CACHE_DIR") or str(Path.home() / ".cache" / "lpbf-gym" / "numba")
    if Path(base).name != fingerprint:  # spawned workers inherit the already-set directory
        os.environ["NUMBA_CACHE_DIR"] = str(Path(base) / fingerprint)
    import numba.core.config

    numba.core.config.reload_config()


_use_fingerprinted_cache()
