"""tyro parsing for the command-line entry points: any bad flag or value is one ``error:`` line, exit 2."""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
from typing import Any, Iterator, NoReturn, Sequence


def tyro_error(text: str) -> str:
    """tyro's boxed error message as one line: its first section, and the first suggestion if it makes one.
    The box is drawn with its title in the top border, or, where the stream is not a terminal (captured
    output), as a title line and dashed rules."""
    sections: list[list[str]] = [[]]
    for line in text.splitlines():
        inner = re.sub(r"^[\s│┃]+|[\s│┃]+$", "", line)
        if line.lstrip().startswith(("╭", "╰", "┏", "┗")) or not inner:
            continue
        if set(inner) <= set("─━-"):
            sections.append([])
        else:
            sections[-1].append(inner)
    if not text.lstrip().startswith(("╭", "┏")) and len(sections) > 1 and len(sections[0]) == 1:
        sections = sections[1:]  # the title line ("Value error") above the first rule
    sections = [s for s in sections if s and not s[0].lower().startswith(("for full helptext", "argument helptext"))]
    if not sections:
        return "bad arguments (see --help)"
    message = " ".join(sections[0])
    for section in sections[1:]:
        if section[0].lower().startswith("perhaps you meant") and len(section) > 1:
            message += f" (perhaps you meant {section[1].split()[0]})"
    return message


def parse(cls: Any, args: Sequence[str] | None, **kwargs) -> Any:
    """``tyro.cli(cls, args=args, **kwargs)``; a problem (a config's ValueError too) -> one ``error:`` line, exit 2."""
    import tyro

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=args, **kwargs)
    except SystemExit as exit_:
        if exit_.code in (0, None):  # --help
            sys.stdout.write(err.getvalue())
            raise
        fail(tyro_error(err.getvalue()))
    except ValueError as e:  # a __post_init__ that tyro did not catch
        fail(message(e))


def message(err: BaseException) -> str:
    """An exception's text for an ``error:`` line (a KeyError's own text, not its repr with quotes)."""
    return str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)


def fail(text: str, code: int = 2) -> NoReturn:
    """The one way a command refuses its input: ``error: <text>`` on stderr, then exit ``code``."""
    print(f"error: {text}", file=sys.stderr)
    raise SystemExit(code) from None


@contextlib.contextmanager
def exits_on(*errors: type[BaseException], code: int = 2, prefix: str = "") -> Iterator[None]:
    """Inside the block, any of ``errors`` becomes one ``error:`` line (``prefix`` + its text) and exit ``code``."""
    try:
        yield
    except errors as err:
        fail(prefix + message(err), code)


def resume_json(path: str | None, setup: dict, what: str) -> dict | None:
    """The results file a rerun adds to: None where there is none yet; refused (one ``error:`` line naming the
    file and the field, exit 2) where it is not JSON or was written for another ``setup`` (field -> value, each
    field the flag of the same name)."""
    import json

    if not path or not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        fail(f"{path}: not {what} ({e})")
    for field, value in setup.items():
        if doc.get(field) != value:
            fail(f"{path}: {field}: {doc.get(field)} there, --{field.replace('_', '-')} {value} here")
    return doc


def result_rows(path: str | None, what: str):
    """``(rows, record)`` for a JSON list of result rows at ``path`` that a rerun appends to (refused in one
    ``error:`` line where the file holds anything but a list): ``record(row)`` prints the row as one JSON line,
    appends it and rewrites the file, so a command cut short keeps the rows it finished."""
    import json

    from sva_jax import io as io_lib

    rows = resume_json(path, {}, f"a JSON list of {what} rows") or []
    if not isinstance(rows, list):
        fail(f"{path}: not a JSON list of {what} rows (a {type(rows).__name__})")

    def record(row: dict) -> None:
        print(json.dumps(row), flush=True)
        rows.append(row)
        if path:
            io_lib.write_json(path, rows, indent=2)

    return rows, record
