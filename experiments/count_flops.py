"""Model FLOPs of one finetune step of a preset's SVA, with and without the latent cache (CPU; nothing runs),
in all and by module scope and pass (forward / backward), so a profile's time can be set beside its FLOPs.

    python -m experiments.count_flops --preset gpu --out experiments/results/flops_gpu_sva.json

Counted on the step's jaxpr (sva_jax/train/flops.py), so the figure does not depend on the machine;
divide by a measured step time and the accelerator's peak for MFU.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    preset: str = "gpu"
    model: str = "sva"
    depth: int = 2  # module names kept of each matmul's scope (SVANet/encoder_0: 2)
    out: str | None = None


def main(a: Args) -> dict:
    from sva_jax import config as config_lib
    from sva_jax.train import flops as flops_lib
    from sva_jax.train import optim, programs, trainer

    rows = {}
    # The step with the VAE encoding every frame, with the latent cache, and with the cache but the video head
    # on every window (as when a batch may hold windows without actions; the step before sample_modes' layout).
    for name, cache, full_head in (("per_step_encoding", False, False), ("latent_cache", True, False),
                                   ("latent_cache_full_video_head", True, True)):
        cfg = config_lib.preset(a.preset, model=a.model, latent_cache=cache)
        sc, d, v = cfg.finetune, cfg.data, cfg.vae
        program = programs.build(cfg, "finetune", programs.DataFiles((), ()), ("a task",), latent_scale=1.0,
                                 actionless_windows=full_head)
        key = jax.random.PRNGKey(0)
        frozen = {s: programs.build(cfg, s, programs.DataFiles((), ()), ()).init(key) for s in cfg.family.frozen_stages}
        n, img, lat = sc.batch_size, (d.image_size, d.image_size, 3), (v.latent_size, v.latent_size, 2 * v.latent_channels)
        frame = lat if program.cached_latents else img
        fake = {"history": np.zeros((n, d.history) + frame, np.float32), "future": np.zeros((n, d.future) + frame, np.float32),
                "trace": np.zeros((n,) + img, np.float32), "actions": np.zeros((n, d.chunk, 7), np.float32),
                "has_actions": np.ones((n,), bool), "language_id": np.zeros((n,), np.int32)}
        tx, lr = optim.optimizer(sc, cfg.optim), optim.schedule(sc, cfg.optim)
        state = jax.eval_shape(lambda p: trainer.init_state(p, tx), program.init(key))
        step = trainer.make_train_step(program.loss, tx, lr, cfg.optim, key)
        args = (state, frozen, program.model_inputs(fake))
        flops = trainer.step_flops(step, *args)
        scopes = flops_lib.flops_by_scope(step, *args, depth=a.depth)
        rows[name] = {
            "batch_size": n, "flops_per_step": flops,
            "by_scope": {k: {**v, "share": sum(v.values()) / flops} for k, v in scopes.items()}}
        print(f"{a.preset} {a.model} {name}: {flops / 1e12:.2f} TFLOP per step", flush=True)
    result = {"preset": a.preset, "model": a.model, "counted_on": "jaxpr (sva_jax/train/flops.py)", **rows}
    if a.out:
        with open(a.out, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
