"""FLOPs and bytes accessed of a preset's finetune step, by XLA's cost analysis of the compiled program, for
the step as it is and for a variant given as training flags (what each part of the model moves); one
variant a call, the rows appended:

    for f in "" "--sva.transformer.dropout 0"; do
      python -m experiments.step_bytes --preset gpu --train-flags="$f" --out experiments/results/step_bytes_cpu2.json
    done

Compiled for the machine it runs on: on a CPU, XLA:CPU's fusion decides the bytes, not a GPU's, so only the
proportions between variants carry over. Nothing is run, so the `gpu` preset's batch of 64 fits a laptop.
Appends one row per model to the list at --out.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from typing import Literal

from sva_jax import cli


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "gpu"
    models: tuple[Literal["sva", "uva", "dp", "dp_tr"], ...] = ("sva",)
    train_flags: str = ""  # training flags on top of the preset, with "=": --train-flags="--sva.transformer.dropout 0"
    batch_size: int | None = None  # default: the preset's finetune batch
    out: str | None = None


def main(argv: Sequence[str] | None = None) -> list:
    a = cli.parse(Args, argv, prog="python -m experiments.step_bytes")
    rows, record = cli.result_rows(a.out, "step-bytes")  # a rerun appends
    os.environ["SVA_JAX_CACHE"] = "0"
    from sva_jax import runtime

    runtime.configure()
    import jax

    from sva_jax import bench

    for model in a.models:
        inputs = bench.step_inputs(bench.ModelBench(preset=a.preset, model=model, batch_size=a.batch_size,
                                                    train_flags=a.train_flags, inference_steps=1))
        compiled = inputs.jit().lower(inputs.state, inputs.frozen, inputs.batch).compile()
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        row = {"preset": a.preset, "model": model, "train_flags": a.train_flags, "device": jax.devices()[0].device_kind,
               "jax": jax.__version__, "batch_size": inputs.batch_size, "bf16": inputs.cfg.bf16,
               "flops": cost.get("flops"), "bytes_accessed": cost.get("bytes accessed"),
               "flops_per_byte": cost["flops"] / cost["bytes accessed"] if cost.get("bytes accessed") else None}
        record(row)
    return rows


if __name__ == "__main__":
    main()
