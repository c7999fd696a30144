"""The one error type for bad input.

Every check of what a user hands in (a CLI argument, a dataset, mesh, weights or settings file, a call of the
Python API) raises :class:`InputError` with a message that names the file, field or argument and says what is
expected. The CLI prints it as one line and exits with code 2; any other exception is a bug in activepose.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

__all__ = ["InputError", "real_array"]


class InputError(ValueError):
    """Input that does not fit what activepose expects; the message names where and what is expected.

    A ``ValueError``, so code written against the library's earlier ``ValueError`` checks keeps working.
    """


def real_array(value, name: str) -> np.ndarray:
    """``value`` as a float array; InputError naming ``name`` for what is not real numbers (strings, ``None``,
    complex or ragged input). Shapes and ranges are the caller's to check."""
    import numpy as np

    try:
        a = np.asarray(value)
    except ValueError as e:  # ragged nested lists
        raise InputError(f"{name}: not an array of numbers ({e})") from None
    if a.dtype == object or a.dtype.kind not in "biuf":
        raise InputError(f"{name}: expected real numbers, got {a.dtype} values")
    return a.astype(float, copy=False)
