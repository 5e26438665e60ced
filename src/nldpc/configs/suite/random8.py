"""A random 8-state unstable linear system with 3 inputs (suite plant file).

``A = Q diag(lambda) Q^-1``-like: a seeded Gaussian matrix rescaled to spectral radius 1.08
(three unstable modes or more), ``B`` seeded Gaussian of shape (8, 3). Fixed by ``seed``,
so the problem is the same on every machine (numpy's PCG64 stream is stable).
"""

import numpy as np

import nldpc


def make_plant(seed=8, radius=1.08):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((8, 8)) / np.sqrt(8)
    A *= radius / np.abs(np.linalg.eigvals(A)).max()
    B = rng.standard_normal((8, 3)) / np.sqrt(3)
    return nldpc.LinearPlant(A.tolist(), B.tolist())
