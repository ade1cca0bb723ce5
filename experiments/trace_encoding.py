"""Trace encoding ablations (paper Fig. 7): spatial alignment and variable-length traces.

Scored as in the paper: FVD (I3D with ``--i3d-weights``, else its named VAE
surrogate), PSNR and SSIM on 256 held-out windows of the unseen tasks (all
of them where fewer exist) whose traces extend beyond the prediction window
(``window_traces="beyond"``: a variable span ending after the last predicted
frame). Every variant, the fixed-span one included, is scored on the same
windows with the same traces; the table prints their digest. Closed-loop
success and trace following stand beside them.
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
    window_traces="beyond",
    variants=(
        Variant("aligned_variable", "SVA: trace channel-stacked with the frames, spans beyond the window",
                _sva("channel", "variable")),
        Variant("sequence", "trace as separate tokens (no spatial alignment)", _sva("sequence", "variable")),
        Variant("fixed_span", "trace restricted to the prediction window", _sva("channel", "fixed")),
    ),
)
