"""Comma-separated name lists (``--tasks a,b``, a repeatable ``--task a --task b,c``), read one way by every
subcommand: an empty list, an empty name between commas and a name given twice are refused before any work,
since each would otherwise be read as something not asked for (every task, or a run made twice)."""
from __future__ import annotations

from bench.errors import UserError


def name_list(value: str | list[str] | None, flag: str, kind: str, example: str,
              omitted: str = "") -> list[str] | None:
    """The names in ``value`` in the order given; None when the flag was not given.  ``kind`` names one item
    ("task"), ``example`` a valid value, ``omitted`` what leaving the flag out means ("every task")."""
    if value is None:
        return None
    given = [value] if isinstance(value, str) else list(value)
    shown = ",".join(given)
    items = [n.strip() for text in given for n in text.split(",")]
    names = [n for n in items if n]
    leave_out = f", or leave {flag} out for {omitted}" if omitted else ""
    if not names:
        raise UserError(f"{flag} {shown!r} names no {kind}",
                        f"name at least one, comma-separated, e.g. {flag} {example}{leave_out}")
    if len(names) != len(items):
        raise UserError(f"{flag} {shown!r} has an empty {kind} name (a stray comma)",
                        f"separate the names by single commas, e.g. {flag} {example}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UserError(f"{flag} names {twice[0]!r} twice", f"name each {kind} once")
    return names
