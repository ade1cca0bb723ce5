"""Trace encoding ablations (paper Fig. 7): spatial alignment and variable-length traces.

Scored by FVD (or its named VAE surrogate) on held-out windows of the unseen
tasks, alongside closed-loop success and trace following.
"""

import dataclasses

from experiments.runner import Experiment, Variant


def _sva(trace_mode: str, span: str):
    def configure(base, unseen, extra_video):
        data = dataclasses.replace(base.data, actionless_tasks=unseen, trace_span=span)
        return dataclasses.replace(base, model="sva", trace_mode=trace_mode, data=data)
    return configure


EXPERIMENT = Experiment(
    name="trace_encoding",
    question="do spatially aligned, variable-length traces predict better futures?",
    variants=(
        Variant("aligned_variable", "SVA: trace channel-stacked with the frames, spans beyond the window",
                _sva("channel", "variable")),
        Variant("sequence", "trace as separate tokens (no spatial alignment)", _sva("sequence", "variable")),
        Variant("fixed_span", "trace restricted to the prediction window", _sva("channel", "fixed")),
    ),
)
