"""``argparse`` value types and the parser of the ``vlapro`` flags: each refusal names what is wrong and what is allowed.

argparse prefixes the flag (``argument --seeds: ...``), so ``--seeds a,b`` reads
``argument --seeds: 'a' is not an int (a comma-separated list of ints >= 0, e.g. 0,1,2)``.
Task and family flags take catalog names (families in either spelling, ``pick-place`` or
``pick_place``) and point at ``vlapro tasks`` / ``vlapro families`` when a name is unknown.
:class:`SuggestingParser` adds the closest flag, subcommand or choice to argparse's errors
(``--sed 3`` -> ``did you mean --seed?``), with the usage of the subcommand that was typed.

Example:
    >>> int_list("0, 1,2")
    (0, 1, 2)
    >>> nonneg_int("-1")
    Traceback (most recent call last):
    ...
    vlapro_envs.experiments.cliargs.FlagValueError: -1 is not an int >= 0
"""

from __future__ import annotations

import argparse
import difflib
import math
import re
from typing import Any, Sequence

from vlapro_envs.errors import VLAProError, short_repr

__all__ = ["FlagValueError", "SuggestingParser", "add_backend", "command_line", "family", "int_list", "name_list", "nonneg_int", "pos_int",
           "pos_int_or_end", "pos_float", "task_name", "task_names", "timeout_kwargs"]


class FlagValueError(VLAProError, argparse.ArgumentTypeError):
    """A flag's text that is not of its type; argparse shows the message after ``argument --flag:``."""


def _int(text: str, low: int, what: str) -> int:
    try:
        v = int(text.strip())
    except ValueError:
        raise FlagValueError(f"{short_repr(text)} is not an int ({what})") from None
    if v < low:
        raise FlagValueError(f"{v} is not an int >= {low}")
    return v


def nonneg_int(text: str) -> int:
    """An int >= 0 (a seed)."""
    return _int(text, 0, "an int >= 0")


def pos_int(text: str) -> int:
    """An int >= 1 (a count)."""
    return _int(text, 1, "an int >= 1")


def pos_int_or_end(text: str) -> int | None:
    """An int >= 1 (chunks), or ``end`` (``None``: to the episode's end; ``--gate-stretch``)."""
    if text.strip().lower() == "end":
        return None
    try:
        return pos_int(text)
    except FlagValueError:
        raise FlagValueError(f"{short_repr(text)} is neither an int >= 1 (chunks) nor 'end'") from None


def pos_float(text: str) -> float:
    """A finite number > 0 (a learning rate)."""
    try:
        v = float(text)
    except ValueError:
        raise FlagValueError(f"{short_repr(text)} is not a number (a finite number > 0)") from None
    if not math.isfinite(v) or v <= 0:
        raise FlagValueError(f"{short_repr(text)} is not a finite number > 0")
    return v


def int_list(text: str) -> tuple[int, ...]:
    """A non-empty comma-separated list of ints >= 0 (``0,1,2``)."""
    parts = [p for p in text.split(",") if p.strip()]
    if not parts:
        raise FlagValueError("is empty (a comma-separated list of ints >= 0, e.g. 0,1,2)")
    return tuple(_int(p, 0, "a comma-separated list of ints >= 0, e.g. 0,1,2") for p in parts)


def name_list(text: str) -> tuple[str, ...]:
    """A non-empty comma-separated list of names (``pick-place,push``)."""
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    if not parts:
        raise FlagValueError("is empty (a comma-separated list of names)")
    return parts


def task_name(text: str) -> str:
    """A catalog task's name (or env id ``VLAPro/<task>-v0``), as the catalog spells it."""
    from vlapro_envs.catalog import get_task
    from vlapro_envs.errors import UnknownTaskError

    try:
        return get_task(text.strip()).name
    except UnknownTaskError:
        from vlapro_envs.catalog import list_tasks

        names = [t.name for t in list_tasks()]
        close = difflib.get_close_matches(text.strip(), names, n=3)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise FlagValueError(f"{short_repr(text)} is not a task; {hint}`vlapro tasks` lists the {len(names)} tasks") from None


def task_names(text: str) -> tuple[str, ...]:
    """A non-empty comma-separated list of catalog task names (``pick-place,push``)."""
    return tuple(task_name(t) for t in name_list(text))


def family(text: str) -> str:
    """A family name in either spelling (``pick-place`` or ``pick_place``), as the catalog spells it."""
    from vlapro_envs.catalog import family_name
    from vlapro_envs.errors import ConfigError

    try:
        return family_name(text)
    except ConfigError as exc:
        raise FlagValueError(f"{short_repr(text)} {exc.why}; `vlapro families` lists them") from None


def _close(word: str, candidates: Sequence[str]) -> str | None:
    found = difflib.get_close_matches(word, sorted(set(candidates)), n=1, cutoff=0.6)
    return found[0] if found else None


class SuggestingParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors name the closest flag, subcommand or choice, and whose
    unknown-flag error shows the usage of the subcommand it was typed after (not the top level).

    argparse's own ``suggest_on_error`` (Python 3.14+) covers choices only; this covers misspelt
    flags too, on every Python this package supports. Subparsers made by
    ``add_subparsers`` are of this class as well.

    Example:
        >>> p = SuggestingParser(prog="demo", exit_on_error=False)
        >>> _ = p.add_argument("--seed")
        >>> p.suggestion("unrecognized arguments: --sed 3")
        'unrecognized arguments: --sed 3 (did you mean --seed?)'
    """

    def _owner(self, namespace: argparse.Namespace) -> "argparse.ArgumentParser":
        """The parser of the deepest subcommand named in ``namespace`` (``self`` if none)."""
        owner: argparse.ArgumentParser = self
        while True:
            subs = [a for a in owner._actions if isinstance(a, argparse._SubParsersAction)]
            name = getattr(namespace, subs[0].dest, None) if subs else None
            if not subs or name not in subs[0].choices:
                return owner
            owner = subs[0].choices[name]

    def suggestion(self, message: str) -> str:
        """``message`` with the closest flag or choice of this parser added, where one is close."""
        if "maybe you meant" in message or "did you mean" in message:
            return message  # argparse's own suggest_on_error (3.14+) said it already
        found = re.match(r"unrecognized arguments: (.*)", message)
        if found:
            flags = [o for a in self._actions for o in a.option_strings]
            hints = []
            for word in found.group(1).split():
                flag = word.split("=", 1)[0]
                best = _close(flag, flags) if flag.startswith("-") else None
                if best:
                    hints.append(f"{best}" if len(hints) else f"did you mean {best}")
            return f"{message} ({', '.join(hints)}?)" if hints else message
        found = re.search(r"invalid choice: '?([^'()]*?)'? \(choose from", message)
        if found:
            choices = [str(c) for a in self._actions if a.choices is not None for c in a.choices]
            best = _close(found.group(1), choices)
            if best:
                return f"{message}; did you mean {best!r}?"
        return message

    def error(self, message: str) -> Any:
        super().error(self.suggestion(message))

    def parse_args(self, args: Sequence[str] | None = None, namespace: Any = None) -> argparse.Namespace:  # type: ignore[override]
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            owner = self._owner(parsed)
            message = "unrecognized arguments: " + " ".join(extras)
            owner.error(owner.suggestion(message) if not isinstance(owner, SuggestingParser) else message)
        return parsed


def timeout_kwargs(args: argparse.Namespace) -> dict[str, float]:
    """``job_timeout`` for :func:`.engine.make_backend` when ``--job-timeout`` was given (else its default)."""
    return {} if args.job_timeout is None else {"job_timeout": args.job_timeout}


def add_backend(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="local worker processes (default) or a Ray cluster")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--workers", type=pos_int, help="local worker processes / local Ray CPUs (default: all cores)")
    p.add_argument("--job-timeout", type=pos_float, default=None, metavar="SECONDS",
                   help="local backend: a job still running after this long has its worker killed and is rerun once, "
                        "then reported (default: 3600)")


def command_line(args: argparse.Namespace) -> str:
    """The command as typed, for a report: ``vlapro`` and the arguments (``args.argv``, else ``sys.argv``), shell-quoted."""
    import shlex
    import sys

    argv = sys.argv[1:] if getattr(args, "argv", None) is None else args.argv
    return "vlapro " + " ".join(shlex.quote(a) for a in argv)
