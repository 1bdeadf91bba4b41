"""The compiled loops (numba) of the 2D feature matcher and of slam2d's registration: machine code loaded from
numba's on-disk cache, or, on the first run after an install or an edit of their source, compiled first (about a
minute on two cores). Commands that use them call :func:`prepare_kernels` before they start any clock, so the
compilation is said ("compiling kernels (first run only)") and never counted as match or SLAM time.

``make install`` runs ``python -m lidarslam.cli.kernels``: a fresh install compiles once, up front.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

# the modules holding cache=True kernels (numba keys its cache by the source file): the feature matcher's, then
# slam2d's registration
MATCHER_MODULES = ("lidarslam.scan2d._segment_kernels", "lidarslam.scan2d._match_kernels")
REGISTRATION_MODULES = ("lidarslam.slam2d._search_kernels", "lidarslam.slam2d._kernels")
SLAM2D_MODULES = (*MATCHER_MODULES, *REGISTRATION_MODULES)
COMPILING = "compiling kernels (first run only, about a minute; later runs load them from the cache)"


def uncached_kernels(modules: tuple[str, ...] = SLAM2D_MODULES) -> list[str]:
    """``module.function`` of every kernel without machine code in numba's cache for this numba, this source and
    this CPU's Python (empty: all load from the cache). Reads numba's own cache index, as its loader does."""
    from numba.core.registry import CPUDispatcher

    missing = []
    for name in modules:
        module = importlib.import_module(name)
        for attr, obj in vars(module).items():
            if not isinstance(obj, CPUDispatcher) or obj.__module__ != name:
                continue
            cache = getattr(obj, "_cache", None)
            try:  # numba's private layout; should it change: assume compiled, say nothing
                cached = bool(cache._cache_file._load_index())  # type: ignore[union-attr]
            except Exception:
                cached = True
            if not cached:
                missing.append(f"{name}.{attr}")
    return missing


def prepare_kernels(say: Callable[[str], None] | None = None, *, slam2d: bool = False, matcher: bool = True) -> bool:
    """Load the feature matcher's kernels (``slam2d``: and the SLAM registration's; ``matcher=False``: those alone,
    as slam2d uses the matcher only with ``frontend.feature_initial``) from the cache, a second or so, compiling
    those the cache lacks after ``say``-ing so; whether anything was compiled."""
    modules = (MATCHER_MODULES if matcher else ()) + (REGISTRATION_MODULES if slam2d else ())
    compile_needed = bool(uncached_kernels(modules))
    if compile_needed and say is not None:
        say(COMPILING)
    if matcher:
        from lidarslam.scan2d.feature_matcher import warm_up as warm_matcher

        warm_matcher()
    if slam2d:
        from lidarslam.slam2d._kernels import warm_up as warm_registration

        warm_registration()
    return compile_needed


def say_on_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def main() -> int:
    """``python -m lidarslam.cli.kernels`` (``make install``): compile what the cache lacks, say what happened."""
    compiled = prepare_kernels(say_on_stderr, slam2d=True)
    print("kernels compiled and cached" if compiled else "kernels already cached", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
