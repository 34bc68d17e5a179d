"""Independent oracles shared by the Lie-group tests."""

import torch


def block_series(A: torch.Tensor) -> torch.Tensor:
    """Σ Aⁿ/(n+1)! — the left Jacobian J_l of ad = A — as the top-right block of matrix_exp([[A, I], [0, 0]])."""
    n = A.shape[-1]
    big = torch.zeros(*A.shape[:-2], 2 * n, 2 * n, dtype=A.dtype)
    big[..., :n, :n] = A
    big[..., :n, n:] = torch.eye(n, dtype=A.dtype)
    return torch.linalg.matrix_exp(big)[..., :n, n:]
