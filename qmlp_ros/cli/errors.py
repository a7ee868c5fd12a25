"""The one error type of the command line."""


class CLIError(Exception):
    """A user error at the command line: printed as one line, exit status 2."""
