"""Shared test settings: example counts per hypothesis profile."""

import os


def examples(n: int) -> int:
    """Example count for a property test: n in CI, 10x under the long profile."""
    return n * 10 if os.environ.get("HYPOTHESIS_PROFILE") == "long" else n
