"""sva_jax.eval: trace-steered closed-loop evaluation of a whole suite in one MJX batch per scene.

    python -m sva_jax.eval --traces held_out                      # the latest training run, held-out demo traces
    python -m sva_jax.eval --traces human --run-dir runs/RUN      # built-in hand-drawn traces
    python -m sva_jax.eval --traces my_traces.json                # {"image_size": [H, W], "traces": [...]}
    python -m sva_jax.eval --policy expert --suite tiny --traces human   # the scripted expert (upper bound)

From Python: ``evaluate(bundle_or_policy, episodes, cfg) -> EvalResults``
(nothing written), ``run(cfg, policy=None)`` for the whole CLI path with
outputs. Episodes come from :mod:`sva_jax.eval.episodes`.
"""

from sva_jax.eval.config import EvalConfig
from sva_jax.eval.episodes import (
    Episode,
    EvalInputError,
    held_out_episodes,
    human_traces_path,
    load_png_folder,
    load_trace_json,
    parse_trace_json,
)
from sva_jax.eval.harness import EpisodeResult, EvalResults, evaluate
from sva_jax.eval.policy import EvalPolicy, PlanInput, expert_policy, from_bundle

__all__ = [
    "Episode",
    "EpisodeResult",
    "EvalConfig",
    "EvalInputError",
    "EvalPolicy",
    "EvalResults",
    "PlanInput",
    "evaluate",
    "expert_policy",
    "from_bundle",
    "held_out_episodes",
    "human_traces_path",
    "load_png_folder",
    "load_trace_json",
    "parse_trace_json",
]
