"""The one way a test waits: for a condition, with a deadline, failing with what it waited for.

A test never sleeps and then asserts (that is a guess about how fast a loaded machine is); it waits until
what it needs is true, and a deadline long enough for a slow machine turns a hang into a clear failure.
"""

import time


def wait_until(predicate, timeout_s: float = 10.0, what: str = "the condition", interval_s: float = 0.02):
    """Call `predicate` until it returns something truthy and return that; raise AssertionError naming `what`
    after `timeout_s` (the predicate gets one last call at the deadline)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(interval_s)
