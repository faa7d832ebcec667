"""The baseline every other BO library uses: Matérn-5/2 with ARD on the flat vector."""

from __future__ import annotations

from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior
from gpytorch.kernels import Kernel

from gmmbo.service.bo.space import PolicySpace


def euclidean_kernel(space: PolicySpace) -> Kernel:
    """Matérn-5/2 with one lengthscale per coordinate of the unit-cube vector.

    Priors are BoTorch's dimension-scaled LogNormal (Hvarfner et al. 2024), the same a
    default ``SingleTaskGP`` gets, so the baseline is given the same care as our kernel.
    """
    return get_covar_module_with_dim_scaled_prior(ard_num_dims=space.dim, use_rbf_kernel=False)
