"""The console scripts' help shows a default only where it tells something (the module's doctest: an example)."""

from __future__ import annotations

import argparse

from selector.help_format import HelpFormatter


def _help(*add: tuple[tuple[str, ...], dict]) -> str:
    p = argparse.ArgumentParser(prog="t", formatter_class=HelpFormatter)
    for args, kwargs in add:
        p.add_argument(*args, **kwargs)
    return " ".join(p.format_help().split())


def test_defaults_that_say_something_are_shown():
    text = _help((("--n",), {"type": int, "default": 0, "help": "count"}),
                 (("--mode",), {"default": "fast", "help": "which"}),
                 (("--keep",), {"action": argparse.BooleanOptionalAction, "default": True, "help": "keep it"}),
                 (("--no-x",), {"action": "store_false", "dest": "x", "help": "turn x off"}))
    assert "count (default: 0)" in text
    assert "which (default: fast)" in text
    assert text.count("(default: True)") == 1  # the boolean option's own, once
    assert "turn x off" in text and "turn x off (default" not in text


def test_a_default_stated_in_the_help_is_not_repeated():
    text = _help((("--listen",), {"action": "append", "help": "endpoints (repeatable; default tcp/0.0.0.0:7447)"}),
                 (("--m",), {"type": float, "default": 1.0, "help": "bound; default: the observed maximum"}),
                 (("--out",), {"default": "x.json", "help": "where (default: beside the input)"}))
    assert text.count("default") == 3
    assert "(default: None)" not in text and "(default: 1.0)" not in text and "(default: x.json)" not in text


def test_a_mention_of_some_default_is_not_a_stated_default():
    text = _help((("--lam",), {"type": float, "default": 0.1, "help": "lambda (the edge's default estimator)"}))
    assert "(the edge's default estimator) (default: 0.1)" in text


def test_suppressed_default_stays_hidden():
    text = _help((("--x",), {"default": argparse.SUPPRESS, "help": "x"}))
    assert "(default" not in text
