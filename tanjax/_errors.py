"""The one base class of expected errors: bad input from the user (a config, a flag, a file).

Its message is one line naming the file (or flag), the key and the value; the command line
turns it into `tanjax: error: ...` and exit status 2. Anything else is a bug and keeps its
traceback.
"""


class InputError(ValueError):
    """Bad input: the message is one line naming the file or flag, the key and the value."""
