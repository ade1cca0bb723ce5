"""How much actionless video helps (paper Fig. 6): robot videos only, + actionless task videos, + another embodiment.

The third variant needs video of another embodiment (the paper: human hands
in a toy sink) given as ``--extra-video FILE.hdf5``; without it the row says so.
"""

import dataclasses

from experiments.runner import Experiment, Variant


def _robot_only(base, unseen, extra_video):
    return dataclasses.replace(base, model="sva", data=dataclasses.replace(base.data, exclude_tasks=unseen))


def _actionless(base, unseen, extra_video):
    return dataclasses.replace(base, model="sva", data=dataclasses.replace(base.data, actionless_tasks=unseen))


def _extra_video(base, unseen, extra_video):
    data = dataclasses.replace(base.data, actionless_tasks=unseen, extra_video=extra_video)
    return dataclasses.replace(base, model="sva", data=data)


EXPERIMENT = Experiment(
    name="actionless",
    question="does actionless video of unseen tasks (and of another embodiment) improve steering?",
    variants=(
        Variant("robot_videos_only", "SVA trained without any data of the unseen tasks", _robot_only),
        Variant("with_actionless", "SVA with the unseen tasks' videos, no actions (the paper's main setting)",
                _actionless),
        Variant("with_extra_video", "as above, plus --extra-video files in the video-only stages", _extra_video,
                needs_extra_video=True),
    ),
)
