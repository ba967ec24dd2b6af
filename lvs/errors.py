"""Errors the CLI maps to exit codes, once, in ``lvs.cli.app.main``.

- :class:`UserError`: bad input from the user; one line on stderr, exit code 2.
- :class:`Diverged`: a training loss became NaN/inf; the last good checkpoint is kept; exit code 3.
"""


class UserError(Exception):
    """Bad input from the user: the message says what was wrong and how to fix it."""


class Diverged(RuntimeError):
    """The loss became NaN/inf; the message names the run and the checkpoint that is kept."""
