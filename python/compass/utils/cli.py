"""argparse types shared by the command lines: a bad number fails at parsing, with the flag's
name and what it must be, instead of deep inside a run."""

from __future__ import annotations

import argparse
import math
from typing import Any, NoReturn

__all__ = ["Parser", "Renamed", "checkpoint_flag", "fail", "given_flags", "fraction", "image_size", "int_list", "name_list", "nonneg_int",
           "positive_float", "positive_int", "take_checkpoint", "weights"]


def _number(text: str, kind: type[int] | type[float]) -> float:
    try:
        value = float(kind(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {'an integer' if kind is int else 'a number'}: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def positive_int(text: str) -> int:
    value = int(_number(text, int))
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def nonneg_int(text: str) -> int:
    value = int(_number(text, int))
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def positive_float(text: str) -> float:
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def fraction(text: str) -> float:
    value = _number(text, float)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {value}")
    return value


def name_list(text: str) -> tuple[str, ...]:
    """Comma-separated names (``rgb,depth``); empty items left out."""
    return tuple(m for m in text.split(",") if m)


def int_list(text: str) -> tuple[int, ...]:
    """Comma-separated whole numbers (``300,400``; empty: none)."""
    try:
        return tuple(int(m) for m in text.split(",") if m.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be whole numbers such as 300,400, got {text!r}") from None


def weights(text: str) -> dict[str, float]:
    """Named numbers, ``m=1,s=0.5,sm=1``."""
    try:
        return {k: float(v) for k, v in (item.split("=") for item in text.split(","))}
    except ValueError:
        raise argparse.ArgumentTypeError(f"must look like m=1,s=0.5,sm=1, got {text!r}") from None


def image_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` (as image tools write it, e.g. ``320x240``) -> (height, width), the order
    of tensors and of the code's ``size`` fields."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must look like 320x240 (width x height), got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"width and height must be at least 1, got {text!r}")
    return h, w


def checkpoint_flag(p: argparse.ArgumentParser, what: str) -> None:
    """``--checkpoint`` (as in training); the old positional spelling is refused with the new one."""
    p.add_argument("--checkpoint", default=None, help=what)
    p.add_argument("old_checkpoint", nargs="?", default=None, help=argparse.SUPPRESS)


def take_checkpoint(args: argparse.Namespace, parser_error: Any) -> None:
    """``--checkpoint`` from either spelling; the parser's error without one."""
    if args.old_checkpoint is not None:
        parser_error(f"the checkpoint is given as --checkpoint {args.old_checkpoint}, not as a positional argument")
    if args.checkpoint is None:
        parser_error("--checkpoint is required")


class Renamed(argparse.Action):
    """An old spelling of a flag, gone: using it is a one-line error that names the new spelling
    (for a switch, with its value `const`). Hidden from ``--help``."""

    def __init__(self, option_strings: list[str], dest: str, new: str = "", const: object = None,
                 nargs: int | str | None = None, **kwargs: object) -> None:
        self.new = new
        kwargs.pop("default", None)  # the new flag's default stands, whichever is added first
        super().__init__(option_strings, dest, nargs=0 if const is not None else nargs, const=const,
                         default=argparse.SUPPRESS, help=argparse.SUPPRESS, **kwargs)  # type: ignore[arg-type]

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        parser.error(f"{option_string} was renamed: use {self.new}" + ("" if self.const is None else f" {self.const}"))


def fail(prog: str, error: BaseException) -> int:
    """Prints `error` as one line, ``PROG: error: ...`` on stderr, and returns the usage-error
    exit code 2 (what argparse returns for a bad flag)."""
    import sys

    text = str(error).strip().splitlines()
    message = text[0] if text else type(error).__name__
    if isinstance(error, OSError) and error.filename is not None and str(error.filename) not in message:
        message = f"{error.filename}: {message}"
    print(f"{prog}: error: {message}", file=sys.stderr)
    return 2


def given_flags(parser: argparse.ArgumentParser, argv: list[str] | None) -> set[str]:
    """The destinations of the flags `argv` gives explicitly (not those left at their
    defaults): what overrides a run's ``--config``. Works through subcommands."""
    import copy
    import sys

    quiet = copy.deepcopy(parser)
    stack = [quiet]
    while stack:
        p = stack.pop()
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                stack.extend(action.choices.values())
            elif not action.required and action.dest != "help":
                action.default = argparse.SUPPRESS
    return set(vars(quiet.parse_args(sys.argv[1:] if argv is None else argv)))


class Parser(argparse.ArgumentParser):
    """The command lines' parser: a usage error is one line on stderr, ``PROG: error: ...
    (PROG --help lists every flag)``, and exit code 2; subcommands get the same. A flag is
    matched whole: an abbreviation (``--max-step``) is an error, not silently another flag."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        import sys

        print(f"{self.prog}: error: {message} ({self.prog} --help lists every flag)", file=sys.stderr)
        raise SystemExit(2)
