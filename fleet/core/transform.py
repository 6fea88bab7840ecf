"""Pseudo-rigid transforms F = R(φ)·U(α, β, γ) (paper eq. 2), their inverse and time derivatives.

R keeps the paper's sign, R(φ) = [[cos φ, sin φ], [−sin φ, cos φ]], which rotates by −φ, so
that Example 1's F2 = [[√3/2, 1/2], [−1/2, √3/2]] is φ = π/6. U = [[α, γ], [γ, β]] must be
symmetric positive definite: α > 0, β > 0, αβ − γ² > 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Matrix = NDArray[np.float64]


class InvalidTransform(ValueError):
    """A transform's parameters do not describe a pseudo-rigid transform."""


@dataclass(frozen=True, order=True)
class TransformParams:
    """The four parameters of one level's transform; also used for their rates and accelerations."""

    phi: float = 0.0
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 0.0

    def with_changes(
        self,
        phi: float | None = None,
        alpha: float | None = None,
        beta: float | None = None,
        gamma: float | None = None,
    ) -> TransformParams:
        """These parameters with the ones given replaced (None keeps a parameter as it is)."""
        return TransformParams(
            self.phi if phi is None else phi,
            self.alpha if alpha is None else alpha,
            self.beta if beta is None else beta,
            self.gamma if gamma is None else gamma,
        )

    def as_array(self) -> NDArray[np.float64]:
        return np.array([self.phi, self.alpha, self.beta, self.gamma], dtype=np.float64)

    @classmethod
    def from_array(cls, values: NDArray[np.float64]) -> TransformParams:
        phi, alpha, beta, gamma = (float(v) for v in values)
        return cls(phi, alpha, beta, gamma)


def validation_error(params: TransformParams) -> str | None:
    """Why `params` is not a valid transform, or None when it is."""
    values = params.as_array()
    if not np.all(np.isfinite(values)):
        return "every parameter must be finite"
    if params.alpha <= 0.0:
        return f"alpha must be > 0 (got {params.alpha:g})"
    if params.beta <= 0.0:
        return f"beta must be > 0 (got {params.beta:g})"
    if params.alpha * params.beta - params.gamma**2 <= 0.0:
        return f"alpha*beta must exceed gamma^2 (got {params.alpha:g}*{params.beta:g} <= {params.gamma:g}^2)"
    return None


def validate(params: TransformParams) -> TransformParams:
    """Return `params` unchanged, or raise InvalidTransform saying what is wrong."""
    error = validation_error(params)
    if error is not None:
        raise InvalidTransform(error)
    return params


def rotation(phi: float) -> Matrix:
    """The paper's R(φ) (a rotation by −φ)."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, s], [-s, c]])


def _rotation_d1(phi: float) -> Matrix:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[-s, c], [-c, -s]])


def stretch(alpha: float, beta: float, gamma: float) -> Matrix:
    """The symmetric stretch-and-shear U."""
    return np.array([[alpha, gamma], [gamma, beta]])


def matrix(params: TransformParams) -> Matrix:
    """F = R(φ)·U(α, β, γ)."""
    return rotation(params.phi) @ stretch(params.alpha, params.beta, params.gamma)


def derivatives(
    params: TransformParams, rates: TransformParams, accelerations: TransformParams
) -> tuple[Matrix, Matrix, Matrix]:
    """F, Ḟ and F̈ for parameters moving with the given first and second time derivatives.

    With R' = dR/dφ and R'' = −R:
    Ḟ = φ̇ R' U + R U̇,   F̈ = (φ̈ R' − φ̇² R) U + 2 φ̇ R' U̇ + R Ü.
    """
    r = rotation(params.phi)
    r1 = _rotation_d1(params.phi)
    u = stretch(params.alpha, params.beta, params.gamma)
    u1 = stretch(rates.alpha, rates.beta, rates.gamma)
    u2 = stretch(accelerations.alpha, accelerations.beta, accelerations.gamma)
    f = r @ u
    f1 = rates.phi * r1 @ u + r @ u1
    f2 = (accelerations.phi * r1 - rates.phi**2 * r) @ u + 2.0 * rates.phi * r1 @ u1 + r @ u2
    return f, f1, f2


def decompose(f: Matrix) -> TransformParams:
    """The parameters (φ, α, β, γ) of any 2×2 F with det F > 0 (its polar decomposition).

    The rotation factor of F = Q·U is the standard rotation by ψ = atan2(f10 − f01, f00 + f11);
    the paper's R(φ) is a rotation by −φ, so φ = −ψ, and U = R(φ)ᵀ F.
    """
    f = np.asarray(f, dtype=np.float64)
    if f.shape != (2, 2) or not np.all(np.isfinite(f)):
        raise InvalidTransform("F must be a finite 2x2 matrix")
    if np.linalg.det(f) <= 0.0:
        raise InvalidTransform(f"det F must be > 0 (got {np.linalg.det(f):g})")
    phi = math.atan2(f[0, 1] - f[1, 0], f[0, 0] + f[1, 1])
    u = rotation(phi).T @ f
    return TransformParams(phi=phi, alpha=float(u[0, 0]), beta=float(u[1, 1]), gamma=float(0.5 * (u[0, 1] + u[1, 0])))
