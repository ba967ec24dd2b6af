"""Errors in the user's input. The CLI turns them into one line on stderr and exit code 2."""


class UserError(Exception):
    """Bad input from the user: the message says what was wrong and how to fix it."""
