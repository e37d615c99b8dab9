"""The one exception type that the command line turns into a one-line message."""


class ServohilError(Exception):
    """A problem with the user's input or environment, reported as one line, exit code 2."""
