"""The Student-t log-density written from the textbook formula, shared by the independent
references of tests/shaping/test_functional.py and tests/shaping/test_shaper_reference.py."""

from __future__ import annotations

import math
from typing import Any


def t_logpdf(r: Any, mu: Any, sigma: Any, nu: Any, ops: Any = math) -> Any:
    """log t(r | mu, sigma, nu); plain floats with ``ops=math``, tensors (autograd) with
    ``ops=torch``."""
    z = (r - mu) / sigma
    return (
        ops.lgamma((nu + 1) / 2)
        - ops.lgamma(nu / 2)
        - 0.5 * ops.log(nu * math.pi)
        - ops.log(sigma)
        - (nu + 1) / 2 * ops.log1p(z * z / nu)
    )
