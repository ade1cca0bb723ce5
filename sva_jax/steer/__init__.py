"""Steer a policy by drawing on its camera image: ``python -m sva_jax.steer`` serves a local web page.

:mod:`sva_jax.steer.service` runs the rollouts (one at a time, in a background
thread, through :func:`sva_jax.eval.harness.evaluate`); :mod:`sva_jax.steer.server`
validates the HTTP requests and serves the page in ``static/``. Importing this
package starts nothing.
"""

from sva_jax.steer.service import SteerConfig, SteerService

__all__ = ["SteerConfig", "SteerService"]
