"""Compile time of a preset's finetune step from an empty cache, as the trainer compiles it and without the
networks' compiler options.

    python -m experiments.step_compile --preset tiny --models sva dp_tr --out experiments/results/step_compile_cpu2.json

``model_options`` is the step as ``trainer`` compiles it (``runtime.jit_model``: on the CPU, XLA's fusion
emitters on for this program although the process turns them off for MJX); ``process_flags`` is the same
step under the process's flags alone (plain ``jax.jit``), as it was compiled before. On a GPU the two are the
same program (no options there). Each variant is lowered and compiled with JAX's persistent cache off, then
run once on the same random batch, whose loss and gradient norm must agree. Appends one row per
(model, variant) to the list at --out.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from typing import Literal

from sva_jax import cli, io


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "gpu"
    models: tuple[Literal["sva", "uva", "dp", "dp_tr"], ...] = ("sva",)
    variants: tuple[Literal["model_options", "process_flags"], ...] = ("model_options", "process_flags")
    batch_size: int | None = None  # default: the preset's finetune batch
    out: str | None = None


def main(argv: Sequence[str] | None = None) -> list:
    a = cli.parse(Args, argv, prog="python -m experiments.step_compile")
    rows = cli.resume_json(a.out, {}, "a JSON list of step-compile rows") or []  # a rerun appends
    if not isinstance(rows, list):
        cli.fail(f"{a.out}: not a JSON list of step-compile rows (a {type(rows).__name__})")
    os.environ["SVA_JAX_CACHE"] = "0"
    from sva_jax import runtime

    runtime.configure()
    import jax

    from sva_jax import bench

    for model in a.models:
        for variant in a.variants:
            inputs = bench.step_inputs(bench.ModelBench(preset=a.preset, model=model, batch_size=a.batch_size,
                                                        inference_steps=1))  # inference steps: sampling only
            jit = runtime.jit_model if variant == "model_options" else jax.jit
            t = time.perf_counter()
            lowered = jit(inputs.train_step).lower(inputs.state, inputs.frozen, inputs.batch)
            lower_s = time.perf_counter() - t
            compiled = lowered.compile()
            compile_s = time.perf_counter() - t - lower_s
            _, metrics = compiled(inputs.state, inputs.frozen, inputs.batch)
            row = {"preset": a.preset, "model": model, "variant": variant, "device": jax.devices()[0].device_kind,
                   "jax": jax.__version__, "host_cores": os.cpu_count(), "batch_size": inputs.cfg.finetune.batch_size,
                   "compiler_options": runtime.model_compiler_options() if variant == "model_options" else None,
                   "lower_s": round(lower_s, 2), "compile_s": round(compile_s, 2), "loss": float(metrics["loss"]),
                   "grad_norm": float(metrics["grad_norm"]), "xla_flags": os.environ.get("XLA_FLAGS", "")}
            print(json.dumps(row), flush=True)
            rows.append(row)
            if a.out:
                io.write_json(a.out, rows, indent=2)
    return rows


if __name__ == "__main__":
    main()
