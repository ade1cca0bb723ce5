"""sva_jax.models."""

from typing import Annotated, TypeVar

import tyro

T = TypeVar("T")

# A model-config field that the training config's model family fills in (sva_jax.models.families):
# not a command-line flag, since any value given there would be overwritten.
Derived = Annotated[T, tyro.conf.Suppress]
