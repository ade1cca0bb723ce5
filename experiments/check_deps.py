"""Which of the dependencies pyproject.toml declares are not installed in this Python.

    python -m experiments.check_deps [--optional imageio-ffmpeg ...]

Prints ``missing: NAME (REQUIREMENT)`` for each declared distribution that is absent (``optional`` after
the ones named by ``--optional``) and exits 1 if any other is absent, else 0. Versions are not compared:
a GPU machine brings its own JAX build. experiments/gpu_session.sh runs it first, so a machine that lacks
a package stops in a second instead of after its data generation.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import os
import re
import sys
import tomllib
from collections.abc import Sequence

from sva_jax import cli

PYPROJECT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pyproject.toml")


@dataclasses.dataclass(frozen=True)
class CheckConfig:
    optional: tuple[str, ...] = ()  # distributions whose absence is reported but does not fail the check
    pyproject: str = PYPROJECT


def requirement_name(requirement: str) -> str:
    """``"mujoco-mjx==3.17.0"`` -> ``"mujoco-mjx"`` (PEP 508: the name comes first)."""
    return re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1)


def missing(requirements: Sequence[str]) -> list[str]:
    """The requirements whose distribution is not installed."""
    out = []
    for req in requirements:
        try:
            importlib.metadata.distribution(requirement_name(req))
        except importlib.metadata.PackageNotFoundError:
            out.append(req)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    cfg = cli.parse(CheckConfig, argv, prog="python -m experiments.check_deps")
    try:
        with open(cfg.pyproject, "rb") as f:
            requirements = tomllib.load(f)["project"]["dependencies"]
    except (OSError, tomllib.TOMLDecodeError, KeyError) as e:
        cli.fail(f"{cfg.pyproject}: project.dependencies: cannot be read ({cli.message(e)})")
    optional = {n.lower().replace("_", "-") for n in cfg.optional}
    failed = False
    for req in missing(requirements):
        name = requirement_name(req)
        soft = name.lower().replace("_", "-") in optional
        failed |= not soft
        print(f"missing: {name} ({req}){' optional' if soft else ''}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
