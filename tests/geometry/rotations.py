"""Shared random rotation inputs for the geometry tests."""

import numpy as np


def random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    """`n` unit vectors, uniform on the sphere."""
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_vectors(rng: np.random.Generator, n: int = 1000) -> np.ndarray:
    """`n` rotation vectors spanning the hard cases.

    A quarter each: angles uniform in (0, pi); tiny angles 1e-9..1e-5 rad (1e-7 among them);
    angles within 1e-6..1e-3 of pi; and exactly zero plus angles exactly 1e-7.
    """
    q = n // 4
    axes = random_axes(rng, n)
    angles = np.concatenate(
        [
            rng.uniform(0.0, np.pi, q),
            10.0 ** rng.uniform(-9, -5, q),
            np.pi - 10.0 ** rng.uniform(-6, -3, q),
            np.where(np.arange(n - 3 * q) % 2 == 0, 0.0, 1e-7),
        ]
    )
    return axes * angles[:, None]
