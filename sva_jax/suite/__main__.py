"""``python -m sva_jax.suite check FILE.bddl [FILE ...]``: see :mod:`sva_jax.suite.check`.

(``python -m sva_jax.suite.libero`` prints the coverage table of the bundled LIBERO files.)
"""

from __future__ import annotations

import sys

COMMANDS = ("check",)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in COMMANDS:
        if args and args[0] in ("-h", "--help"):
            print(__doc__)
            return 0
        what = f"unknown command {args[0]!r}; " if args else ""
        print(f"error: {what}usage: python -m sva_jax.suite check FILE.bddl [FILE ...]", file=sys.stderr)
        return 2
    from sva_jax.suite import check

    return check.main(args[1:])


if __name__ == "__main__":
    raise SystemExit(main())
