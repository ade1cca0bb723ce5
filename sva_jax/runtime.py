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

FUSION_EMITTERS = "xla_cpu_use_fusion_emitters"
TRITON_GEMM = "xla_gpu_enable_triton_gemm"
CPU_FLAG = f"--{FUSION_EMITTERS}=false"


def cpu_xla_flags(flags: str) -> str:
    """``XLA_FLAGS`` with the CPU fusion-emitter option added, unless it is already set either way."""
    if FUSION_EMITTERS in flags:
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


def model_compiler_options() -> dict | None:
    """XLA options for the networks' programs (train steps, encoders, samplers), none of which holds MJX:

    - on the CPU, the fusion emitters back on for them alone. :func:`configure` turns the emitters off for
      the whole process for MJX's sake, but without them XLA:CPU compiles a reduction over an array with a
      unit axis very slowly: a sum over a (2, 1, 32, 64) array 11.4 s against 0.1 s, and the tiny SVA
      finetune step about three times longer (BUILD_NOTES.md, "Install quirks"). None where the process has
      them on (``XLA_FLAGS`` does not turn them off): XLA builds that do not know the option refuse it.
    - on a GPU, XLA's Triton GEMM fusions off (matmuls through cuBLAS): the gpu SVA finetune step compiled
      in 55.5 s from an empty cache instead of 74.5 s (Triton's tilings are autotuned per matmul fusion;
      cuBLAS picks its algorithm in one call) and ran at the same speed (50.6 against 50.9 ms, same loss;
      H200, BUILD_NOTES.md, "Compile and step levers"). Left alone where ``XLA_FLAGS`` sets the option
      either way.
    """
    import jax

    flags = os.environ.get("XLA_FLAGS", "")
    backend = jax.default_backend()
    if backend == "cpu":
        return {FUSION_EMITTERS: True} if f"{FUSION_EMITTERS}=false" in flags else None
    if backend == "gpu" and TRITON_GEMM not in flags:
        return {TRITON_GEMM: False}
    return None


def model_options_with(compiler_options: dict | None = None) -> dict | None:
    """:func:`model_compiler_options` with ``compiler_options`` of the caller's own on top (None: neither)."""
    return {**(model_compiler_options() or {}), **(compiler_options or {})} or None


def jit_model(fn, compiler_options: dict | None = None, **kwargs):
    """``jax.jit`` for a program of the networks alone (no MJX inside): :func:`model_options_with`."""
    import jax

    return jax.jit(fn, compiler_options=model_options_with(compiler_options), **kwargs)


def on_host():
    """Context in which JAX's computations on uncommitted inputs run on this process's first CPU device.

    For fresh parameters (``trainer``): on an H200 host a stage's initialization took 45-71 s (each stage's
    done.json ``prepare_s.init``), most likely XLA:GPU compiling the initializer as about one kernel per
    tensor; XLA:CPU compiles it as one module (UVA's 96 M parameters initialized in 16 s on a busy 2-core
    CPU). The state is then placed on the devices once. On a CPU-only process this is the default device,
    and nothing changes.
    """
    import jax

    return jax.default_device(host_device())


def host_device():
    """This process's first CPU device (:func:`on_host`)."""
    import jax

    return jax.local_devices(backend="cpu")[0]


HOST_DEVICE_FLAG = "xla_force_host_platform_device_count"


def host_device_count() -> int:
    """The cores this process may run on: JAX CPU devices for :func:`configure`'s ``host_render``."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no sched_getaffinity (macOS)
        return os.cpu_count() or 1


def _host_devices(n: int) -> None:
    """JAX's CPU backend with ``n`` devices, unless the user chose a count or the backends are up already
    (then the host renders on one device, as it did before: slower, not wrong)."""
    import jax

    current = getattr(jax.config, "jax_num_cpu_devices", None)
    if current is None:  # a JAX without the option: XLA's own flag, read when the CPU client starts
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{HOST_DEVICE_FLAG}={n}".strip()
    elif current < 0:  # the user's own count wins
        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:  # "should be updated before backends are initialized"
            pass


def configure(host_render: bool = False) -> None:
    """Apply the settings above to this process (call before any JAX computation).

    ``host_render``: this process renders frames on the host's CPU (``--render-device cpu``). Where an
    accelerator plugin is installed, JAX's CPU backend then gets one device per core
    (:func:`host_device_count`) and the frame program runs on all of them at once
    (``sim.render.FrameRenderer``): XLA:CPU spreads one program over cores poorly (on a 2-core CPU one device
    rendered 63 frames/s with both cores and 41 with one, two devices 76-79; a 16-core GPU host's one device
    151: BUILD_NOTES.md, "Rendering on the host"). Nothing else changes, since every other
    program of those processes runs on the accelerator or on the first CPU device. Left alone where the user
    set the count (``jax_num_cpu_devices``, ``XLA_FLAGS``) and on a CPU-only install, whose default backend the
    CPU is (the trainer and evaluator would then see several devices).
    """
    accelerator = _accelerator_plugin()
    if not accelerator:
        os.environ["XLA_FLAGS"] = cpu_xla_flags(os.environ.get("XLA_FLAGS", ""))
    if host_render and accelerator and HOST_DEVICE_FLAG not in os.environ.get("XLA_FLAGS", ""):
        _host_devices(host_device_count())
    folder = cache_dir()
    if folder is None:
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", folder)
    # Cache every program that took a second or more to compile (JAX's default), of any size.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
