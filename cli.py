"""Command-line checks shared by train.py, eval.py, reproduce.py, bench.py and plots.py.

A bad flag value is refused while parsing, as argparse refuses an unknown choice: the usage, one
line naming the flag, the value and what is allowed, exit status 2, before any work starts.
"""

import argparse
import os


def number(kind: type, low=None, high=None, low_open: bool = False):
    """An argparse `type`: a `kind` (int or float) in [low, high] (low excluded if low_open)."""
    name = {int: "an integer", float: "a number"}[kind]
    if low is not None and high is not None:
        allowed = f"{name} in {'(' if low_open else '['}{low}, {high}]"
    elif low is not None:
        allowed = f"{name} {'>' if low_open else '>='} {low}"
    else:
        allowed = name

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {allowed}, got {text!r}") from None
        too_low = low is not None and (value <= low if low_open else value < low)
        if too_low or (high is not None and value > high) or value != value:  # NaN
            raise argparse.ArgumentTypeError(f"expected {allowed}, got {text!r}")
        return value

    parse.__name__ = allowed  # argparse names the type in some messages
    return parse


positive_int = number(int, 1)  # counts, sizes, steps, workers, threads
nonnegative_int = number(int, 0)  # seeds, budgets where 0 means none
positive_float = number(float, 0, low_open=True)  # rates, weights


def one_of(valid, what: str = "value"):
    """An argparse `type`: one name of `valid`, listed in the error."""
    def parse(text: str):
        if text not in valid:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; valid: "
                                             f"{', '.join(sorted(valid))}")
        return text

    parse.__name__ = what
    return parse


def comma_list(item, what: str = "value"):
    """An argparse `type`: comma-separated items, each parsed by `item` (a type as above);
    returns the list. An empty item ('peg,,lift') is refused."""
    def parse(text: str):
        parts = text.split(",")
        if not all(parts):
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}s, got {text!r}")
        return [item(p) for p in parts]

    parse.__name__ = f"{what} list"
    return parse


def existing_path(text: str) -> str:
    """An argparse `type`: a file or folder that exists."""
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(f"no such file or folder: {text!r}")
    return text


def refuse(parser: argparse.ArgumentParser, err: Exception):
    """A deeper check's error (Config, --set, a checkpoint) as argparse answers: usage, one
    line, exit status 2. Library callers of the same code still get the ValueError."""
    parser.error(str(err).splitlines()[0] if str(err) else type(err).__name__)
