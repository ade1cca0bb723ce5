"""Steering with held-out traces of unseen tasks (paper Fig. 4 and 5): SVA vs UVA, DP and DP-Tr.

No model gets actions of the unseen tasks; SVA and UVA see their videos
(actionless), the diffusion policies train on robot data only, as in the paper.
Every model is evaluated on the unseen tasks' held-out demo traces and, as in
Fig. 4's bottom rows, on the suite's built-in hand-drawn sketches
(``--traces human``; the row says so where a suite has none).
"""

import dataclasses

from experiments.runner import Experiment, Variant


def _model(model: str, trace_mode: str | None = None):
    def configure(base, unseen, extra_video):
        data = dataclasses.replace(base.data, actionless_tasks=unseen)
        return dataclasses.replace(base, model=model, trace_mode=trace_mode, data=data)
    return configure


EXPERIMENT = Experiment(
    name="steerability",
    question="does a trace steer the policy on tasks it has no actions for?",
    variants=(
        Variant("sva", "SVA: trace image channel-stacked with the frames (spatially aligned), actionless video "
                "of the unseen tasks", _model("sva")),
        Variant("uva", "UVA: the same video-action model without a trace (language only)", _model("uva")),
        Variant("dp", "Diffusion Policy: no trace, robot data only", _model("dp")),
        Variant("dp_tr", "DP-Tr: Diffusion Policy with the trace image as an extra input, robot data only",
                _model("dp_tr")),
    ),
    trace_sets=("held_out", "human"),
)
