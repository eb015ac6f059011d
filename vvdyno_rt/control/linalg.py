"""The one piece of linear algebra the core needs beyond numpy: the matrix exponential, for the exact (ZOH)
discretizations done once at start-up (observer, design). Scaling and squaring with a Taylor series: for the
small, well-conditioned matrices here (2-5 states, |A dt| << 1) it agrees with scipy.linalg.expm to ~1e-15
(tests/test_tick.py checks it), and it keeps scipy out of the core's imports.
"""

from __future__ import annotations

import math

import numpy as np


def expm(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    norm = float(np.max(np.sum(np.abs(a), axis=1))) if a.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm / 0.25)))) if norm > 0.25 else 0
    x = a / (2.0 ** s)
    n = a.shape[0]
    out = np.eye(n)
    term = np.eye(n)
    for k in range(1, 30):  # |x| <= 1/4: the terms fall below 1e-17 well before k = 20
        term = term @ x / k
        out = out + term
        if float(np.max(np.abs(term))) < 1e-18 * float(np.max(np.abs(out))):
            break
    for _ in range(s):
        out = out @ out
    return out
