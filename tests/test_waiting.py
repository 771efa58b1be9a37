"""The test suite's one way to wait: wait_until returns the condition's value or fails by name."""

import pytest
from waiting import wait_until


def test_wait_until_returns_the_first_truthy_value():
    calls = iter([0, None, "", 7, 8])
    assert wait_until(lambda: next(calls), 5.0) == 7


def test_wait_until_fails_naming_what_it_waited_for():
    with pytest.raises(AssertionError, match="the doorbell"):
        wait_until(lambda: False, 0.05, "the doorbell")
