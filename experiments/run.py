"""``python -m experiments.run --experiment steerability|actionless|trace_encoding [--preset demo|gpu|paper]``.

Trains every variant (resumable), evaluates each on the unseen tasks' held-out
traces, and writes ``{experiment}.md`` / ``.json`` / ``.mcap`` next to the runs.
"""

from experiments import actionless, steerability, trace_encoding
from experiments.runner import ExperimentConfig, prepare, run
from sva_jax import cli, runtime

EXPERIMENTS = {e.name: e for e in (steerability.EXPERIMENT, actionless.EXPERIMENT, trace_encoding.EXPERIMENT)}


def main(argv=None) -> None:
    runtime.configure()
    cfg = cli.parse(ExperimentConfig, argv, prog="python -m experiments.run")
    experiment = EXPERIMENTS[cfg.experiment]
    with cli.exits_on(ValueError):
        prepare(cfg, experiment)
    run(cfg, experiment)


if __name__ == "__main__":
    main()
