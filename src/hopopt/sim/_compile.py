"""Compiled evaluation of CasADi Functions: moved to `hopopt.compiled` (one cache for the plants and the controllers).

This module re-exports it so existing imports keep working; new code imports
`hopopt.compiled`. See that module for the cache folder (`cache_dir()`), the
flags, the fallback and `HOPOPT_NO_JIT`.
"""

from __future__ import annotations

from hopopt.compiled import BufferedCall, cache_dir, compiled

__all__ = ["compiled", "BufferedCall", "cache_dir"]
