"""The one exception type the CLI turns into a single stderr line (no traceback)."""


class UserError(Exception):
    """Bad input from the user: a file, key or value that cannot be used. ``str(e)`` is one line."""

    exit_code = 1


class UsageError(UserError):
    """Bad command-line usage (unknown suite, task, variant...); exit code 2."""

    exit_code = 2
