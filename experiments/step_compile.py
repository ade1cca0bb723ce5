"""Compile time and memory of a preset's train step (the finetune's, or any stage's) from an empty cache, as
the trainer compiles it and without the networks' compiler options.

    python -m experiments.step_compile --preset tiny --models sva dp_tr --out experiments/results/step_compile_cpu2.json

``model_options`` is the step as ``trainer`` compiles it (``runtime.jit_model``: on the CPU, XLA's fusion
emitters on for this program although the process turns them off for MJX; on a GPU, Triton's GEMM fusions
off); ``process_flags`` is the same step under the process's flags alone (plain ``jax.jit``), as it was
compiled before. Each variant is lowered and compiled with JAX's persistent cache off, then
run once on the same random batch, whose loss and gradient norm must agree. Each row has the compiled
program's memory (XLA's ``memory_analysis``: ``temp_bytes``, the one scratch buffer a step asks for, beside
its argument and output bytes) and the step's model FLOPs (matmuls and convolutions counted on its jaxpr, as
the trainer's MFU counts them: ``model_flops``), so two --train-flags runs compare what a size costs without
timing it. Appends one row per (model, stage, variant) to the list at --out.

``--stages vae pretrain finetune`` does each stage's step in turn (the vae stage's step is the VAE's on
frames, at the preset's vae batch):

    python -m experiments.step_compile --preset gpu --models sva --stages vae --variants model_options \
        --option-sets xla_gpu_enable_triton_gemm=true --timed-steps 20

``--option-sets`` adds one variant per set of XLA options given to this program alone on top of the
trainer's (``key=value[,key=value]``), to try what a compiler option buys and costs on a GPU:

    python -m experiments.step_compile --preset gpu --variants model_options \
        --option-sets xla_gpu_enable_triton_gemm=false xla_gpu_autotune_level=0 --timed-steps 20

``--timed-steps N`` then times N further steps of each variant (the state fed back), so an option that
compiles faster but gives slower kernels shows as a larger ``step_ms``.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import time
from collections.abc import Sequence
from typing import Literal

from sva_jax import cli


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "gpu"
    models: tuple[Literal["sva", "uva", "dp", "dp_tr"], ...] = ("sva",)
    # the stages whose step is compiled, each for the models that have it
    stages: tuple[Literal["vae", "pretrain", "finetune"], ...] = ("finetune",)
    variants: tuple[Literal["model_options", "process_flags"], ...] = ("model_options", "process_flags")
    # more variants: XLA options for this program on top of the trainer's, each "key=value[,key=value]"
    option_sets: tuple[str, ...] = ()
    timed_steps: int = 0  # steps timed after the first run of each variant (0: none)
    # compile and measure only, no run (no loss, no step time): a preset's step on a machine without the
    # memory for its buffers (the gpu preset's VAE step on the CPU)
    compile_only: bool = False
    train_flags: str = ""  # training flags on top of the preset, with "=": --train-flags="--sva.transformer.dropout 0"
    batch_size: int | None = None  # default: the preset's batch of each stage
    out: str | None = None


def parse_options(text: str) -> dict:
    """``"a=true,b=0"`` -> ``{"a": True, "b": 0}`` (booleans, integers, floats, else strings); ValueError
    naming the item that is not ``key=value``."""
    options = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"{item!r} is not key=value")
        value = value.strip()
        if value.lower() in ("true", "false"):
            options[key.strip()] = value.lower() == "true"
            continue
        for kind in (int, float):
            try:
                options[key.strip()] = kind(value)
                break
            except ValueError:
                pass
        else:
            options[key.strip()] = value
    return options


def memory_bytes(compiled) -> dict:
    """XLA's memory analysis of a compiled program: the scratch (temp) buffer a run allocates in one piece,
    its arguments, outputs and code; {} where the backend gives none."""
    m = compiled.memory_analysis()
    if m is None:
        return {}
    return {"temp_bytes": int(m.temp_size_in_bytes), "argument_bytes": int(m.argument_size_in_bytes),
            "output_bytes": int(m.output_size_in_bytes), "code_bytes": int(m.generated_code_size_in_bytes)}


def main(argv: Sequence[str] | None = None) -> list:
    a = cli.parse(Args, argv, prog="python -m experiments.step_compile")
    rows, record = cli.result_rows(a.out, "step-compile")  # a rerun appends; each row written when done
    if a.timed_steps < 0:
        cli.fail("--timed-steps: must be >= 0")
    if a.compile_only and a.timed_steps:
        cli.fail("--timed-steps: needs the steps run (leave out --compile-only)")
    extra = {}
    for text in a.option_sets:
        try:
            extra[text] = parse_options(text)
        except ValueError as e:
            cli.fail(f"--option-sets: {e}")
    os.environ["SVA_JAX_CACHE"] = "0"
    from sva_jax import runtime

    runtime.configure()
    import jax

    from sva_jax import bench
    from sva_jax.models import families
    from sva_jax.train import trainer

    runs = [(m, s) for m, s in itertools.product(a.models, a.stages) if s in families.get(m).stages]
    for stage in a.stages:
        if all(stage not in families.get(m).stages for m in a.models):
            cli.fail(f"--stages: no model of --models {' '.join(a.models)} has a {stage} stage")

    for model, stage in runs:
        flops = None  # the step's model FLOPs, the same for every variant: counted once
        for variant in (*a.variants, *extra):
            inputs = bench.step_inputs(bench.ModelBench(preset=a.preset, model=model, batch_size=a.batch_size,
                                                        train_flags=a.train_flags,
                                                        inference_steps=1), stage)  # inference steps: sampling only
            if flops is None:
                flops = trainer.step_flops(inputs.train_step, inputs.state, inputs.frozen, inputs.batch)
            if variant == "process_flags":
                step, options = jax.jit(inputs.train_step, donate_argnums=(0,)), None  # the state, as the trainer
            else:
                options = runtime.model_options_with(extra.get(variant))  # what inputs.jit compiles with
                step = inputs.jit(extra.get(variant))
            t = time.perf_counter()
            lowered = step.lower(inputs.state, inputs.frozen, inputs.batch)
            lower_s = time.perf_counter() - t
            try:
                compiled = lowered.compile()
            except Exception as e:  # an option this XLA build does not know: say so, go on with the next
                if variant not in extra:
                    raise
                record({"preset": a.preset, "model": model, "stage": stage, "variant": variant,
                        "compiler_options": options, "error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"})
                continue
            compile_s = time.perf_counter() - t - lower_s
            memory = memory_bytes(compiled)
            loss = grad_norm = step_ms = None
            if not a.compile_only:
                state, metrics = compiled(inputs.state, inputs.frozen, inputs.batch)
                loss, grad_norm = float(metrics["loss"]), float(metrics["grad_norm"])
            if a.timed_steps:
                t = time.perf_counter()
                for _ in range(a.timed_steps):
                    state, metrics = compiled(state, inputs.frozen, inputs.batch)
                jax.block_until_ready(metrics)
                step_ms = round((time.perf_counter() - t) / a.timed_steps * 1e3, 2)
            row = {"preset": a.preset, "model": model, "stage": stage, "variant": variant,
                   "device": jax.devices()[0].device_kind, "jax": jax.__version__, "host_cores": os.cpu_count(),
                   "batch_size": inputs.batch_size, "compiler_options": options, "lower_s": round(lower_s, 2),
                   "compile_s": round(compile_s, 2), "model_flops": flops, **memory,
                   "loss": loss, "grad_norm": grad_norm, "timed_steps": a.timed_steps, "step_ms": step_ms,
                   "train_flags": a.train_flags,
                   "xla_flags": os.environ.get("XLA_FLAGS", "")}
            record(row)
    return rows


if __name__ == "__main__":
    main()
