"""Process-wide JAX settings every command-line entry point applies first (never at import time).

* On CPU, XLA's fusion emitters make MJX programs 10-20x slower to compile
  and run: ``--xla_cpu_use_fusion_emitters=false`` is added to ``XLA_FLAGS``
  unless the user's flags already mention that option. Only on a CPU-only
  install: XLA builds that ship with GPU plugins may not know the option
  and abort on an unknown flag (jaxlib 0.11 does).
* JAX's persistent compilation cache is on, so a second invocation (a
  resumed training chunk, an evaluation after training) loads compiled
  programs instead of compiling them again: ``JAX_COMPILATION_CACHE_DIR`` if
  set, else, where a GPU / TPU plugin is installed, ``$XDG_CACHE_HOME/sva_jax/jax``
  (``~/.cache/sva_jax/jax``). ``SVA_JAX_CACHE=0`` turns it off.

Both must happen before JAX creates its backends, i.e. before the first
array is made; :func:`configure` is idempotent and is called by
``python -m sva_jax.train`` / ``eval`` / ``data.generate`` / ``bench`` and
``python -m experiments.run``.
"""

from __future__ import annotations

import os

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def cpu_xla_flags(flags: str) -> str:
    """``XLA_FLAGS`` with the CPU fusion-emitter option added, unless it is already set either way."""
    if "xla_cpu_use_fusion_emitters" in flags:
        return flags
    return f"{flags} {CPU_FLAG}".strip()


def _accelerator_plugin() -> bool:
    """Whether a GPU / TPU build of jaxlib's PJRT plugins is installed (else JAX can only run on the CPU)."""
    from importlib import metadata

    names = {(d.metadata["Name"] or "").lower().replace("_", "-") for d in metadata.distributions()}
    return any(n.startswith(("jax-cuda", "jax-rocm", "libtpu")) for n in names)


def cache_dir() -> str | None:
    """The persistent compilation cache folder, or None when turned off (``SVA_JAX_CACHE=0``).

    On a CPU-only install the cache is used only when ``JAX_COMPILATION_CACHE_DIR`` is set: XLA:CPU
    logs a scary (harmless) machine-feature error for every program it loads back.
    """
    if os.environ.get("SVA_JAX_CACHE", "1") == "0":
        return None
    explicit = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if explicit:
        return explicit
    if not _accelerator_plugin():
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "sva_jax", "jax")


def configure() -> None:
    """Apply the settings above to this process (call before any JAX computation)."""
    if not _accelerator_plugin():
        os.environ["XLA_FLAGS"] = cpu_xla_flags(os.environ.get("XLA_FLAGS", ""))
    folder = cache_dir()
    if folder is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
    # Cache every program that took a second or more to compile (JAX's default), of any size.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
