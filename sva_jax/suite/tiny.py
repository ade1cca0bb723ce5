"""The `tiny` suite: six tasks in one scene, covering every goal predicate.

One scene means one MuJoCo model, so all six tasks run as worlds of a single
vectorized batch (one compile). Used by the tests and by the default run.
"""

from __future__ import annotations


from sva_jax.suite.task import Atom, Entity, Region, Task

SCENE = "TINY_KITCHEN"


def _entities(drawer: float | None = None, knob: float | None = None) -> tuple[tuple[Entity, ...], tuple[Entity, ...]]:
    fixtures = (
        Entity("wooden_cabinet_1", "wooden_cabinet", Region((-0.05, -0.05), (-0.27, -0.27)), joint_init=drawer),
        Entity("flat_stove_1", "flat_stove", Region((-0.05, -0.05), (0.26, 0.26)), joint_init=knob),
    )
    objects = (
        Entity("akita_black_bowl_1", "akita_black_bowl", Region((-0.24, -0.2), (-0.09, -0.05))),
        Entity("plate_1", "plate", Region((-0.24, -0.2), (0.06, 0.1))),
        Entity("cube_1", "cube", Region((-0.09, -0.06), (-0.02, 0.02), (-0.2, 0.2))),
        Entity("basket_1", "basket", Region((0.13, 0.16), (-0.02, 0.02))),
    )
    return fixtures, objects


def _task(name: str, language: str, goal: tuple[Atom, ...], drawer=None, knob=None, max_steps=300) -> Task:
    fixtures, objects = _entities(drawer, knob)
    return Task(name=name, scene=SCENE, language=language, objects=objects, fixtures=fixtures, goal=goal,
                max_steps=max_steps)


def tasks() -> tuple[Task, ...]:
    return (
        _task("put_the_black_bowl_on_the_plate", "put the black bowl on the plate",
              (Atom("On", ("akita_black_bowl_1", "plate_1")),)),
        _task("put_the_cube_in_the_basket", "put the cube in the basket",
              (Atom("In", ("cube_1", "basket_1")),)),
        _task("open_the_drawer_of_the_cabinet", "open the drawer of the cabinet",
              (Atom("Open", ("wooden_cabinet_1",)),)),
        _task("close_the_drawer_of_the_cabinet", "close the drawer of the cabinet",
              (Atom("Close", ("wooden_cabinet_1",)),), drawer=0.14),
        _task("turn_on_the_stove", "turn on the stove", (Atom("TurnOn", ("flat_stove_1",)),)),
        _task("turn_off_the_stove", "turn off the stove", (Atom("TurnOff", ("flat_stove_1",)),), knob=1.2),
    )
