"""``python -m sva_jax.train [--preset demo] [--model sva] [--trace-mode channel] [--trace-span variable] ...``

Runs the stages vae -> pretrain -> finetune (``--stage`` picks one) of a
preset; every field of :class:`sva_jax.config.TrainConfig` is a flag except
the model fields that the model's family derives (``--help`` lists them with
the chosen preset's values as defaults). A bad flag or value prints one
``error:`` line and exits with code 2.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from typing import Sequence

from sva_jax import cli
from sva_jax import config as config_lib


@dataclasses.dataclass(frozen=True)
class _Preset:
    preset: config_lib.PresetName = "demo"


def parse(argv: Sequence[str]) -> config_lib.TrainConfig:
    """``--preset`` picks the defaults, then every other flag applies on top of that preset."""
    chosen, rest = cli.parse(_Preset, list(argv), return_unknown_args=True, add_help=False,
                             prog="python -m sva_jax.train")
    return cli.parse(config_lib.TrainConfig, rest, default=config_lib.preset(chosen.preset),
                     prog="python -m sva_jax.train", description=__doc__)


def main(argv: Sequence[str] | None = None) -> int:
    from sva_jax import runtime
    from sva_jax.train import checkpoint, trainer

    runtime.configure()
    cfg = parse(sys.argv[1:] if argv is None else argv)
    with cli.exits_on(trainer.NonFiniteLoss, code=3), \
            cli.exits_on(checkpoint.RunFolderError, FileNotFoundError, ValueError):
        results = trainer.train(cfg)
    summary = {stage: r.get("metrics", {}) if isinstance(r, dict) else r for stage, r in results.items()}
    print(json.dumps({"run_dir": cfg.resolved_run_dir(), "stages": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
