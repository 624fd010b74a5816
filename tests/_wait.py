"""``wait_for``: the one polling helper of the tests that watch real processes and sessions."""

from __future__ import annotations

import time
from typing import Any, Callable


def wait_for(pred: Callable[[], Any], timeout: float = 10.0, step: float = 0.05) -> Any:
    """Poll ``pred`` every ``step`` seconds until it returns something truthy or ``timeout``
    seconds passed; its last value (truthy: the condition held)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()
