"""The one exception type that means "the user's input is wrong".

The CLI turns it into a single line on stderr and exit status 2; anything else is a bug and keeps
its traceback.
"""


class QvlaInputError(ValueError):
    """Bad input: an unreadable model, a calibration buffer that does not fit, a bad option."""

    def __init__(self, message: str):
        # One line, always: the CLI prints str(self) as the whole diagnostic.
        super().__init__(" ".join(str(message).split()))
