"""Errors that the CLI reports as one line and exit code 2 (bad input or usage), and warning lines."""

import sys


class InputError(Exception):
    """Bad input from the user: a file that is missing, unreadable or malformed.

    The message names the file and the problem; the CLI prints it on one line and exits with 2.
    """


def warn(message: str) -> None:
    """One warning line on stderr (stdout stays for results), as the CLI prints them."""
    print(f"sceneloc: warning: {message}", file=sys.stderr, flush=True)
