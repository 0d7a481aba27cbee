"""The ``--help`` layout of every console script of the distribution.

:class:`HelpFormatter` is argparse's :class:`~argparse.ArgumentDefaultsHelpFormatter` with the noise taken
out: an option's default is appended to its help only when there is one to show and the help does not
already say it. ``(default: None)`` says nothing (the option's own text tells what happens without it), a
flag's ``(default: False)`` says what its name does, and ``(default: the package's assets) (default: None)``
says it twice.

The module imports the standard library only, and nothing of the selector, so it also works copied alone into
a ``selector/`` folder without the package's ``__init__`` (a namespace package, as in the Zenoh router's
image, which carries no NumPy).

>>> import argparse
>>> p = argparse.ArgumentParser(prog="demo", formatter_class=HelpFormatter)
>>> _ = p.add_argument("--n", type=int, default=3, help="how many")
>>> _ = p.add_argument("--out", help="where (default: the working folder)")
>>> _ = p.add_argument("--json", help="also write the summary here")
>>> _ = p.add_argument("--quiet", action="store_true", help="print nothing")
>>> _ = p.add_argument("--lam", type=float, default=0.1, help="lambda (the edge's default)")
>>> print(p.format_help())  # doctest: +NORMALIZE_WHITESPACE
usage: demo [-h] [--n N] [--out OUT] [--json JSON] [--quiet] [--lam LAM]
<BLANKLINE>
options:
  -h, --help   show this help message and exit
  --n N        how many (default: 3)
  --out OUT    where (default: the working folder)
  --json JSON  also write the summary here
  --quiet      print nothing
  --lam LAM    lambda (the edge's default) (default: 0.1)
<BLANKLINE>
"""

from __future__ import annotations

import argparse
import re

__all__ = ["HelpFormatter"]

# Help text that states its own default: "(default: ...)", "(default 3)", "default: ...", "(repeatable;
# default tcp/...)". A mere mention ("the edge's default estimator") does not count.
_STATES_DEFAULT = re.compile(r"\(default\b|\bdefault:|;\s*default\b", re.IGNORECASE)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Append ``(default: X)`` to an option's help only where X is news; see the module's docstring."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (action.default is None
                or isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction)
                or "%(default)" in text or _STATES_DEFAULT.search(text)):
            return action.help
        return super()._get_help_string(action)
