"""``python -m sva_jax.train [--preset demo] [--model sva] [--trace-mode channel] [--trace-span variable] ...``

Runs the stages vae -> pretrain -> finetune (``--stage`` picks one) of a
preset; every field of :class:`sva_jax.config.TrainConfig` is a flag
(``--help`` lists them with the chosen preset's values as defaults).
"""

from __future__ import annotations

import json
import sys
from typing import Sequence

import tyro

from sva_jax import config as config_lib


def _pop_option(argv: list[str], name: str) -> str | None:
    """Remove ``name VALUE`` / ``name=VALUE`` from argv, returning VALUE."""
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
            del argv[i : i + 2]
            return value
        if arg.startswith(name + "="):
            del argv[i]
            return arg.split("=", 1)[1]
    return None


def parse(argv: Sequence[str]) -> config_lib.TrainConfig:
    argv = list(argv)
    name = _pop_option(argv, "--preset") or "demo"
    if name not in config_lib.PRESETS:
        raise SystemExit(f"error: --preset must be one of {config_lib.PRESETS}, got {name!r}")
    span = _pop_option(argv, "--trace-span")
    if span is not None:  # a top-level alias of --data.trace-span, the paper's ablation switch
        argv += ["--data.trace-span", span]
    return tyro.cli(config_lib.TrainConfig, default=config_lib.preset(name), args=argv,
                    prog="python -m sva_jax.train", description=__doc__)


def main(argv: Sequence[str] | None = None) -> int:
    from sva_jax import runtime
    from sva_jax.train import checkpoint, trainer

    runtime.configure()
    cfg = parse(sys.argv[1:] if argv is None else argv)
    try:
        results = trainer.train(cfg)
    except (checkpoint.RunFolderError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except trainer.NonFiniteLoss as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    summary = {stage: r.get("metrics", {}) if isinstance(r, dict) else r for stage, r in results.items()}
    print(json.dumps({"run_dir": cfg.resolved_run_dir(), "stages": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
