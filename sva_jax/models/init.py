"""Parameter initialization shared by every model."""

from __future__ import annotations

from typing import Any, Callable

import jax

from sva_jax import runtime


def init_unoptimized(fn: Callable[..., Any], *args: Any) -> Any:
    """Run an init function compiled without backend optimization.

    Eager flax init compiles every op separately, and with optimization XLA's
    CPU backend spends minutes on the random initializers (about 90 s for the
    VAE alone, 2.7 s without); initial values do not depend on the level.
    """
    options = {"xla_backend_optimization_level": 0, **(runtime.model_compiler_options() or {})}
    return jax.jit(fn, compiler_options=options)(*args)
