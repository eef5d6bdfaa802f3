"""bumarl.allocator: glibc's thresholds are raised where glibc is the C library."""

from __future__ import annotations

import platform
import sys

import pytest

from bumarl.allocator import retain_freed_memory


def test_sets_thresholds_under_glibc() -> None:
    on_glibc = sys.platform == "linux" and platform.libc_ver()[0] == "glibc"
    assert retain_freed_memory() is on_glibc


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"largest_reused": 0}, "largest_reused"),
        ({"kept_free": -1}, "kept_free"),
        ({"largest_reused": 2**31}, "largest_reused"),
    ],
)
def test_rejects_sizes_outside_range(kwargs: dict[str, int], name: str) -> None:
    with pytest.raises(ValueError, match=rf"^{name} must lie in \(0, 2\*\*31\)"):
        retain_freed_memory(**kwargs)
