"""One exception type for every problem the user can fix (bad file, bad option).

The CLI turns a :class:`MeshregError` into one line on stderr and exit code 2.
"""


class MeshregError(ValueError):
    """An error in the user's input, with a message fit to print as one line."""
