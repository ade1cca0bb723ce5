"""Parameter initialization shared by every model."""

from __future__ import annotations

from typing import Any, Callable

from sva_jax import runtime


def init_unoptimized(fn: Callable[..., Any], *args: Any) -> Any:
    """Run an init function compiled without backend optimization.

    Eager flax init compiles every op separately, and with optimization XLA's
    CPU backend spends minutes on the random initializers (about 90 s for the
    VAE alone, 2.7 s without); initial values do not depend on the level.
    Inside a trace (``jax.eval_shape`` of a stage's state: the trainer's
    precompile) ``fn`` itself, since compiler options belong to a top-level
    jit only and nothing is compiled there.
    """
    import jax

    tracer = getattr(jax.core, "Tracer", ())  # () matches nothing: where JAX drops the name, always compiled
    if any(isinstance(a, tracer) for a in jax.tree.leaves(args)):
        return fn(*args)
    return runtime.jit_model(fn, compiler_options={"xla_backend_optimization_level": 0})(*args)
