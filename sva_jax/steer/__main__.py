"""``python -m sva_jax.steer [--run-dir RUN] [--port 8765] [--host 127.0.0.1] [--suite tiny] [--image-size 128]``.

Serves the steering page at http://HOST:PORT/ until Ctrl-C. Without
``--run-dir`` it serves the scripted expert (it ignores the drawn trace).
Bad flags or an unusable run print one ``error:`` line and exit with code 2.
"""

from __future__ import annotations

from typing import Sequence


def parse_args(argv: Sequence[str] | None = None):
    """SteerConfig from the command line; any problem -> one ``error:`` line, exit 2."""
    from sva_jax import cli
    from sva_jax.steer.service import SteerConfig

    return cli.parse(SteerConfig, argv, prog="python -m sva_jax.steer")


def main(argv: Sequence[str] | None = None) -> None:
    from sva_jax import cli, runtime

    runtime.configure()
    cfg = parse_args(argv)

    from sva_jax.eval.episodes import EvalInputError
    from sva_jax.steer.server import make_server
    from sva_jax.steer.service import SteerService

    with cli.exits_on(EvalInputError, OSError):
        service = SteerService(cfg)
        server = make_server(service, verbose=True)
    service.start()
    host, port = server.server_address[:2]
    print(f"steering {service.policy.name} on suite {service.suite!r}: http://{host}:{port}/  (Ctrl-C stops)",
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        service.close()


if __name__ == "__main__":
    main()
