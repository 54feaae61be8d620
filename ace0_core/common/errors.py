"""User-facing errors: one line that names the problem and the fix."""

from __future__ import annotations

import functools
import sys
from typing import Callable, TypeVar

T = TypeVar("T")


class Ace0Error(Exception):
    """An error caused by the user's input or setup, printed as one line without a traceback."""


def exit_on_user_error(fn: Callable[..., T]) -> Callable[..., T]:
    """Wrap a console entry point so that an `Ace0Error` prints one line and exits with status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Ace0Error as err:
            print(f"error: {err}", file=sys.stderr)
            raise SystemExit(2) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130) from None

    return wrapper
