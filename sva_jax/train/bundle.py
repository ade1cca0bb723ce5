"""What evaluation needs from a training run: a policy as pure functions, plus its data contract.

``load_bundle(run_dir)`` (in :mod:`sva_jax.train.policy`) restores the EMA
weights of the last finetune checkpoint and wraps the model's family
functions in a :class:`PolicyBundle`; the eval harness only ever sees this
object, so SVA (every trace mode), UVA, DP, DP-Tr and any registered family
plug into it the same way.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import numpy as np

from sva_jax.data.windows import ActionStats, WindowSpec

Array = Any

# act(history, history_mask, trace, lang, key, proprio=None) -> actions
#   history      (B, h', H, W, 3) float32 in [-1, 1], oldest first, last = current frame
#   history_mask (B, h') bool, False where a frame before the episode start was repeated
#   trace        (B, H, W, 3) float32 in [-1, 1] (traces.render_uint8 -> loader.images_to_float)
#   lang         (B, D) float32 from embed_language
#   key          PRNG key
#   proprio      (B, D) float32, window.proprio's keys of the current step in environment units (the
#                simulator's State.obs), for a policy trained with --data.proprio; None otherwise
#   -> actions   (B, chunk, 7) float32 in environment units (normalization undone)
ActFn = Callable[..., Array]

# predict_video(history, history_mask, trace, lang, key, proprio=None) -> (future (B, h, H, W, 3) in [-1, 1], actions)
VideoFn = Callable[..., tuple[Array, Array]]


@dataclasses.dataclass(frozen=True)
class PolicyBundle:
    name: str  # e.g. "sva-channel", "uva", "dp", "dp_tr"
    model: str  # "sva" | "uva" | "dp" | "dp_tr"
    run_dir: str
    step: int  # training step of the restored checkpoint
    suite: str
    data_dir: str  # folder holding the run's {task}_demo.hdf5 files
    window: WindowSpec  # history frames, frame stride, chunk, image_hw of the model
    uses_trace: bool
    action_stats: ActionStats
    act: ActFn  # pure and jit-able: close over params, never mutate
    embed_language: Callable[[Sequence[str]], np.ndarray]  # host-side: instructions -> (B, D) float32
    predict_video: VideoFn | None = None  # None for models without a video head (DP, DP-Tr)
    encode_frames: Callable[[Array], Array] | None = None  # (B, H, W, 3) [-1,1] -> frozen-VAE latents (FVD surrogate)

    @property
    def image_hw(self) -> tuple[int, int]:
        assert self.window.image_hw is not None, "a trained bundle always fixes image_hw"
        return tuple(self.window.image_hw)
