"""Domain-alignment and distillation losses, each its own ``nn.Module`` (thuml/tllib style).

* :class:`MMDLoss` -- DASEIN eq. 6 (biased V-statistic), single or multi Gaussian kernel.
* :class:`LMMDLoss` -- DASEIN eq. 7 (DSAN local MMD), the UDA loss of steps 1 and 2.
* :class:`DomainAdversarialLoss` & co. -- the DANN baseline.
* :class:`MaskedDistillationLoss` -- the confidence-masked KD term of step 2.
"""

from .dann import (
    DomainAdversarialLoss,
    DomainDiscriminator,
    GradientReverseFunction,
    GradientReverseLayer,
    WarmStartGradientReverseLayer,
)
from .kd import MaskedDistillationLoss, confidence_mask
from .kernels import (
    GaussianKernel,
    MultipleGaussianKernel,
    gaussian_kernel_matrix,
    multi_kernel_bandwidths,
    pairwise_sq_dists,
)
from .lmmd import LMMDLoss
from .mmd import MMDLoss

__all__ = [
    "GaussianKernel",
    "MultipleGaussianKernel",
    "gaussian_kernel_matrix",
    "multi_kernel_bandwidths",
    "pairwise_sq_dists",
    "MMDLoss",
    "LMMDLoss",
    "GradientReverseFunction",
    "GradientReverseLayer",
    "WarmStartGradientReverseLayer",
    "DomainDiscriminator",
    "DomainAdversarialLoss",
    "confidence_mask",
    "MaskedDistillationLoss",
]
