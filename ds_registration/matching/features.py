r"""Per-vertex features for the initial matching: the learned spectral convolution, and axiomatic ones.

The Deep Shells feature extractor (Eisenberger et al. 2020, §4.1; METHOD.md §2) filters the SHOT
signal :math:`F` (n × 352) in the Laplace–Beltrami basis :math:`\Phi` (first 200 eigenpairs):

.. math::
    \hat F = \Phi^\top A F, \qquad
    \Gamma_{i,l,l'} = \sum_{j=0}^{15} w_{l,l',j} \cos\!\Big(\frac{\pi j \lambda_i}{T}\Big) + b_{l,l'}, \qquad
    \hat G_{i,l'} = \sum_l \Gamma_{i,l,l'} \hat F_{i,l}, \qquad G = \Phi \hat G .

The filter depends on the eigenvalue only, so the output does not depend on eigenvector signs or on
rotations inside eigenspaces, and one set of weights transfers across meshes.

Without trained weights the library uses axiomatic features: SHOT low-pass filtered in the same basis
(:func:`spectral_lowpass`, the network with :math:`\Gamma \equiv 1`), or the wave kernel signature
(:func:`wave_kernel_signature`), which depends on the intrinsic geometry only and so not on how the
surface is sampled.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = ["SpectralConvFeatures", "spectral_lowpass", "wave_kernel_signature"]



class SpectralConvFeatures(torch.nn.Module):
    r"""One spectral convolution layer on SHOT (Deep Shells' feature extractor).

    Parameters
    ----------
    in_channels : int
        Input descriptor dimension (352 for SHOT).
    out_channels : int
        Output feature dimension (120 in the reference).
    num_cosines : int
        Cosine terms of the filter, :math:`j = 0 \dots J-1` (16 in the reference).
    frequency_range : float
        :math:`T`, in the eigenvalue units of the preprocessing (textbook convention: 2.5e4, which is
        the reference's 5e4 in its doubled units).
    nonlinearity : bool
        Apply a ReLU after the synthesis (the paper's :math:`h`; the reference has none).
    """

    def __init__(self, in_channels=352, out_channels=120, num_cosines=16, frequency_range=2.5e4, nonlinearity=False):
        super().__init__()
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.num_cosines = int(num_cosines)
        self.frequency_range = float(frequency_range)
        self.nonlinearity = bool(nonlinearity)
        self.filter = torch.nn.Linear(self.num_cosines, self.in_channels * self.out_channels)

    @torch.no_grad()
    def init_lowpass(self, projection: np.ndarray) -> "SpectralConvFeatures":
        r"""Start from the untrained mode: :math:`\Gamma_{i} \equiv P` for every eigenvalue, so the output is the
        low-passed SHOT :math:`\Phi\Phi^\top A F` projected by ``projection`` :math:`P` (C_in × C_out), e.g. its
        principal directions. Training then only has to improve on a working matcher."""
        projection = np.asarray(projection, dtype=np.float32)
        if projection.shape != (self.in_channels, self.out_channels):
            raise ValueError(f"projection must be {self.in_channels} x {self.out_channels}, got {projection.shape}")
        self.filter.weight.zero_()
        self.filter.bias.copy_(torch.from_numpy(projection.reshape(-1)))
        return self

    def hyperparameters(self) -> dict:
        return {
            "in_channels": self.in_channels,
            "out_channels": self.out_channels,
            "num_cosines": self.num_cosines,
            "frequency_range": self.frequency_range,
            "nonlinearity": self.nonlinearity,
        }

    def forward(self, descriptors: torch.Tensor, evals: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
        """``descriptors`` (n, C_in), ``evals`` (k,), ``evecs`` (n, k), ``mass`` (n,) → features (n, C_out)."""
        spectrum = evecs.T @ (mass[:, None] * descriptors)  # (k, C_in)
        j = torch.arange(self.num_cosines, dtype=evals.dtype, device=evals.device)
        basis = torch.cos(torch.pi * evals[:, None] * j[None, :] / self.frequency_range)  # (k, J)
        gamma = self.filter(basis.to(self.filter.weight.dtype)).view(-1, self.in_channels, self.out_channels)
        out_spectrum = torch.einsum("il,ilm->im", spectrum.to(gamma.dtype), gamma)
        out = evecs.to(gamma.dtype) @ out_spectrum
        return torch.relu(out) if self.nonlinearity else out


def spectral_lowpass(signal: np.ndarray, evecs: np.ndarray, mass: np.ndarray) -> np.ndarray:
    r"""Project a per-vertex signal on the span of ``evecs``: :math:`\Phi\Phi^\top A F`."""
    return evecs @ (evecs.T @ (mass[:, None] * signal))


def wave_kernel_signature(evals: np.ndarray, evecs: np.ndarray, num_energies: int = 100, variance: float = 6.0) -> np.ndarray:
    r"""Wave kernel signature (Aubry, Schlickewei, Cremers 2011), L2-normalised per vertex.

    .. math::
        \mathrm{WKS}(x, e) = \frac{\sum_k \phi_k(x)^2 \exp\!\big(-(e - \log\lambda_k)^2 / 2s^2\big)}
                                  {\sum_k \exp\!\big(-(e - \log\lambda_k)^2 / 2s^2\big)}

    with energies :math:`e` log-spaced over the spectrum and :math:`s` = ``variance`` × the energy step.
    The constant eigenfunction is skipped. Returns (n, num_energies).
    """
    lam = np.maximum(np.asarray(evals[1:], dtype=np.float64), 1e-12)
    phi2 = np.asarray(evecs[:, 1:], dtype=np.float64) ** 2
    log_lam = np.log(lam)
    energies = np.linspace(log_lam[0], log_lam[-1], num_energies)
    sigma = variance * (energies[1] - energies[0])
    weights = np.exp(-((energies[None, :] - log_lam[:, None]) ** 2) / (2 * sigma**2))  # (k, E)
    wks = (phi2 @ weights) / weights.sum(axis=0)[None, :]
    return wks / np.linalg.norm(wks, axis=1, keepdims=True)
