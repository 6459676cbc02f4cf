"""A calibrated, robust noise model for ICP relative-pose factors.

Open3D's ``get_information_matrix_from_point_clouds`` is ``sum J^T J`` over the correspondences with
unit (1 m) point noise: its *scale* says nothing about the real registration error, which is
dominated by correlated effects (different sampling of the same surfaces by two scans, range
noise, occlusion edges), not by independent point noise.  So before an ICP result becomes a
``BetweenFactorPose3`` its covariance is calibrated by simulation:

1. random pairs of stops in the scene (3-8 m apart, line of sight, clear of obstacles), true poses
   on the terrain; one simulated scan at each;
2. ``register`` from the truth perturbed the way a CPS prior would be (a few cm, a few mrad);
3. error ``e = Logmap(T_true^-1 T_est)`` in the GTSAM Pose3 tangent [rot; trans];
4. two models fitted on the training trials:

   * ``"inflation"``: ``Sigma = k * inv(information)``, ``k`` set so that the training NEES has
     mean 6 (or median = the chi2(6) median) -- keeps the per-registration geometry
     (a corridor is weak along its axis);
   * ``"empirical"``: one fixed 6x6 ``Sigma = mean(e e^T)`` over the training trials;

5. the mode whose held-out (test) NEES mean is closest to 6 (in log ratio) is chosen.

NEES of a 6-dof error under a consistent covariance is chi2(6): mean 6, 95 % quantile 12.59.

The factor's noise model is wrapped in a robust kernel (Cauchy by default: redescending, so a
gross mis-registration that slipped through the acceptance rules is almost ignored; Huber keeps a
constant pull and a precise ICP factor 2 m off can still drag a cm-level CPS solution by cm).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from scipy import stats

from cpsgraph.errors import MappingError
from cpsgraph.estimation.factors import gaussian_noise
from cpsgraph.geometry import FloatArray
from cpsgraph.registration.icp import Registration

logger = logging.getLogger(__name__)

CalibrationMode = Literal["inflation", "empirical"]
RobustKernel = Literal["cauchy", "huber", "none"]

CHI2_6_MEAN = 6.0
CHI2_6_MEDIAN = float(stats.chi2.median(6))  # 5.348
CHI2_6_P95 = float(stats.chi2.ppf(0.95, 6))  # 12.592
DEFAULT_ROBUST_K = float(np.sqrt(CHI2_6_P95))  # 3.55: whitened-norm threshold at the chi2(6) 95 % point


@dataclass
class IcpTrial:
    """One simulated registration against the truth."""

    T_i_j_true: FloatArray  # (4, 4) T_target_source truth (target = stop i, source = stop j)
    registration: Registration
    error_tangent: FloatArray  # (6,) Logmap(T_true^-1 T_est), [rot rad; trans m]
    distance_m: float

    @property
    def raw_nees(self) -> float:
        e = self.error_tangent
        return float(e @ self.registration.information_6x6 @ e)


@dataclass
class IcpNoiseCalibration:
    """The chosen noise model for ICP between-factors, with its consistency figures."""

    mode: CalibrationMode
    inflation: float  # k of Sigma = k * inv(information) (fitted even when mode == "empirical")
    covariance_6x6: FloatArray  # empirical fixed covariance, [rot; trans] (fitted even when mode == "inflation")
    train_nees_mean: float  # of the chosen mode
    test_nees_mean: float
    test_nees_chi2_p95_fraction: float  # held-out fraction with NEES < chi2(6) 95 % quantile
    n_rejected: int  # registrations rejected by the acceptance rules (train + test)
    n_train: int = 0  # accepted trials used
    n_test: int = 0
    raw_train_nees_mean: float = float("nan")  # Open3D's information used as-is
    raw_test_nees_mean: float = float("nan")
    raw_test_nees_median: float = float("nan")
    alternative: dict[str, float] = field(default_factory=dict)  # the other mode's test figures
    robust_kernel: RobustKernel = "cauchy"
    robust_k: float = DEFAULT_ROBUST_K

    def covariance_for(self, registration: Registration) -> FloatArray:
        """6x6 covariance [rot; trans] of this registration's ``T_target_source``."""
        if self.mode == "empirical":
            return np.array(self.covariance_6x6, dtype=np.float64)
        info = np.asarray(registration.information_6x6, dtype=np.float64)
        try:
            cov = self.inflation * np.linalg.inv(info)
        except np.linalg.LinAlgError as exc:
            raise MappingError(f"registration information is singular: {exc}") from exc
        return 0.5 * (cov + cov.T)

    def noise_model(self, registration: Registration) -> gtsam.noiseModel.Base:
        """Gaussian with :meth:`covariance_for`, wrapped in the robust kernel.

        Built with ``factors.gaussian_noise`` (``smart=False``): GTSAM's default constructor turns a
        covariance whose off-diagonal entries are ALL below 1e-9 (absolute) into a diagonal one: a
        precise registration (10 urad, 0.1 mm: cross terms sigma_i sigma_j rho <= 1e-9) would silently
        lose every correlation (tests/test_icp.py).  The calibrated covariances of the comparisons are
        far above that (experiments/README.md, "CPS vs ICP"), so their figures did not move."""
        gaussian = gaussian_noise(self.covariance_for(registration))
        if self.robust_kernel == "none":
            return gaussian
        if self.robust_kernel == "huber":
            estimator = gtsam.noiseModel.mEstimator.Huber.Create(self.robust_k)
        else:
            estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(self.robust_k)
        return gtsam.noiseModel.Robust.Create(estimator, gaussian)


def icp_between_factor(
    key_i: int, key_j: int, registration: Registration, calibration: IcpNoiseCalibration
) -> gtsam.BetweenFactorPose3:
    """``BetweenFactorPose3(x_i, x_j, T_i_j)`` from a registration with target = scan i, source = scan j.

    For body poses ``T_i_j = T_world_i^-1 T_world_j``.  A rejected registration raises
    :class:`MappingError` (do not put it in the graph).
    """
    if not registration.accepted:
        raise MappingError(f"refusing a factor from a rejected registration: {registration.reason}")
    return gtsam.BetweenFactorPose3(
        key_i, key_j, gtsam.Pose3(registration.T_target_source), calibration.noise_model(registration)
    )


# --------------------------------------------------------------------------------------------
# fitting (pure, on arrays)


def nees(errors_tangent: FloatArray, covariances: FloatArray) -> FloatArray:
    """(n,) e^T Sigma^-1 e for errors (n, 6) and covariances (n, 6, 6) or one (6, 6)."""
    E = np.asarray(errors_tangent, dtype=np.float64).reshape(-1, 6)
    C = np.asarray(covariances, dtype=np.float64)
    if C.ndim == 2:
        C = np.broadcast_to(C, (len(E), 6, 6))
    return np.einsum("ni,ni->n", E, np.linalg.solve(C, E[..., None])[..., 0])


def fit_inflation(raw_nees: FloatArray, statistic: Literal["mean", "median"] = "mean") -> float:
    """k such that NEES / k has mean 6 (or median = chi2(6) median) on these trials."""
    d = np.asarray(raw_nees, dtype=np.float64)
    if len(d) == 0:
        raise MappingError("no accepted trials to fit an inflation factor")
    if statistic == "median":
        return float(np.median(d) / CHI2_6_MEDIAN)
    return float(np.mean(d) / CHI2_6_MEAN)


def fit_empirical_covariance(errors_tangent: FloatArray) -> FloatArray:
    """Second moment about zero (a bias is part of the error), 6x6 [rot; trans]."""
    E = np.asarray(errors_tangent, dtype=np.float64).reshape(-1, 6)
    if len(E) < 7:
        raise MappingError(f"an empirical 6x6 covariance needs >= 7 trials, got {len(E)}")
    C = np.einsum("ni,nj->ij", E, E) / len(E)
    return 0.5 * (C + C.T)


def _stats(d: FloatArray) -> dict[str, float]:
    return {
        "nees_mean": float(np.mean(d)),
        "nees_median": float(np.median(d)),
        "chi2_p95_fraction": float(np.mean(d < CHI2_6_P95)),
    }


def calibrate_from_trials(
    train: Sequence[IcpTrial],
    test: Sequence[IcpTrial],
    inflation_statistic: Literal["mean", "median"] = "mean",
    mode: CalibrationMode | None = None,
    robust_kernel: RobustKernel = "cauchy",
    robust_k: float = DEFAULT_ROBUST_K,
) -> IcpNoiseCalibration:
    """Fit both models on the accepted training trials, score on the accepted test trials, choose."""
    n_rejected = sum(not t.registration.accepted for t in (*train, *test))
    train_ok = [t for t in train if t.registration.accepted]
    test_ok = [t for t in test if t.registration.accepted]
    if len(train_ok) < 7 or len(test_ok) < 1:
        raise MappingError(
            f"too few accepted registrations to calibrate: {len(train_ok)} train, {len(test_ok)} test "
            f"({n_rejected} rejected)"
        )
    E_train = np.array([t.error_tangent for t in train_ok])
    E_test = np.array([t.error_tangent for t in test_ok])
    raw_train = np.array([t.raw_nees for t in train_ok])
    raw_test = np.array([t.raw_nees for t in test_ok])

    k = fit_inflation(raw_train, inflation_statistic)
    C = fit_empirical_covariance(E_train)
    figures = {
        "inflation": (_stats(raw_train / k), _stats(raw_test / k)),
        "empirical": (_stats(nees(E_train, C)), _stats(nees(E_test, C))),
    }
    if mode is None:
        mode = min(figures, key=lambda m: abs(np.log(figures[m][1]["nees_mean"] / CHI2_6_MEAN)))  # type: ignore[assignment]
    assert mode is not None
    other = "empirical" if mode == "inflation" else "inflation"
    chosen_train, chosen_test = figures[mode]
    alternative = {f"{other}_train_nees_mean": figures[other][0]["nees_mean"]}
    alternative.update({f"{other}_test_{key}": value for key, value in figures[other][1].items()})
    alternative[f"{mode}_test_nees_median"] = chosen_test["nees_median"]
    calibration = IcpNoiseCalibration(
        mode=mode,
        inflation=k,
        covariance_6x6=C,
        train_nees_mean=chosen_train["nees_mean"],
        test_nees_mean=chosen_test["nees_mean"],
        test_nees_chi2_p95_fraction=chosen_test["chi2_p95_fraction"],
        n_rejected=n_rejected,
        n_train=len(train_ok),
        n_test=len(test_ok),
        raw_train_nees_mean=float(np.mean(raw_train)),
        raw_test_nees_mean=float(np.mean(raw_test)),
        raw_test_nees_median=float(np.median(raw_test)),
        alternative=alternative,
        robust_kernel=robust_kernel,
        robust_k=robust_k,
    )
    logger.info(
        "ICP noise calibration: mode %s, inflation %.3g, NEES train %.2f test %.2f (%.0f %% < chi2 95 %%), "
        "raw Open3D NEES test mean %.3g; %s; %d rejected",
        mode, k, calibration.train_nees_mean, calibration.test_nees_mean,
        100 * calibration.test_nees_chi2_p95_fraction, calibration.raw_test_nees_mean, alternative, n_rejected,
    )
    return calibration
