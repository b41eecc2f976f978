"""Random test rays shared by the test modules."""

import numpy as np


def random_rays(n, lo, hi, rng, tmax=np.inf):
    """``n`` float32 rays (N, 8) from uniform origins in [lo, hi] in uniform directions."""
    rays = np.zeros((n, 8), np.float32)
    rays[:, 0:3] = rng.uniform(lo, hi, (n, 3))
    d = rng.normal(size=(n, 3))
    rays[:, 4:7] = d / np.linalg.norm(d, axis=1, keepdims=True)
    rays[:, 7] = tmax
    return rays
