"""How much actionless video helps (paper Fig. 6): robot videos only, + actionless task videos, + another embodiment.

The third variant adds video of another embodiment (the paper: human hands in
a toy sink). By default that is the simulated two-finger hand of
:mod:`sva_jax.sim.hand` doing every trained task (generated with the robot's
demos, ``python -m sva_jax.data.generate --embodiment hand``); files given
with ``--extra-video FILE.hdf5`` (e.g. real hand videos) replace it.
"""

import dataclasses

from experiments.runner import Experiment, Variant

OTHER_EMBODIMENT = "hand"  # the third row's video when no --extra-video is given


def _robot_only(base, unseen, extra_video):
    return dataclasses.replace(base, model="sva", data=dataclasses.replace(base.data, exclude_tasks=unseen))


def _actionless(base, unseen, extra_video):
    return dataclasses.replace(base, model="sva", data=dataclasses.replace(base.data, actionless_tasks=unseen))


def _extra_video(base, unseen, extra_video):
    if extra_video:
        data = dataclasses.replace(base.data, actionless_tasks=unseen, extra_video=extra_video)
    else:
        data = dataclasses.replace(base.data, actionless_tasks=unseen, embodiment_video=(OTHER_EMBODIMENT,))
    return dataclasses.replace(base, model="sva", data=data)


EXPERIMENT = Experiment(
    name="actionless",
    question="does actionless video of unseen tasks (and of another embodiment) improve steering?",
    variants=(
        Variant("robot_videos_only", "SVA trained without any data of the unseen tasks", _robot_only),
        Variant("with_actionless", "SVA with the unseen tasks' videos, no actions (the paper's main setting)",
                _actionless),
        Variant("with_extra_video", "as above, plus another embodiment's video in the video-only stages: the "
                "simulated hand's of every trained task, or the --extra-video files", _extra_video),
    ),
)
