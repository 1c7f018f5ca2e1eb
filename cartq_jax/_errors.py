"""The one exception type for bad input."""


class InputError(ValueError):
    """Input that stops a run before it writes anything: the message is one
    line naming the problem (file, line, field, allowed values), and the
    command-line tools print it and exit with code 2."""
