"""Parameter initialization shared by every model."""

from __future__ import annotations

from typing import Any, Callable

from sva_jax import runtime


def init_unoptimized(fn: Callable[..., Any], *args: Any) -> Any:
    """Run an init function compiled without backend optimization.

    Eager flax init compiles every op separately, and with optimization XLA's
    CPU backend spends minutes on the random initializers (about 90 s for the
    VAE alone, 2.7 s without); initial values do not depend on the level.
    """
    return runtime.jit_model(fn, compiler_options={"xla_backend_optimization_level": 0})(*args)
