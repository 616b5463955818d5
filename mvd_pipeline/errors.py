"""User-facing errors: one line naming the problem and the fix, exit code 2."""


class UserError(Exception):
    """Bad input from the user. The CLI prints `error: <message>` on one line and exits 2.

    Raise it *before* anything is written, so that bad input never leaves a half-written dataset,
    checkpoint or results file behind.
    """

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(" ".join(message.split()))  # always one line
