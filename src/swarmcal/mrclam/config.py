"""Settings and constants of the MR.CLAM model (see the package docstring for what they mean)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from swarmcal.gbp.robust import RobustKernel
from swarmcal.team import SolverConfig

NoiseMode = Literal["paper", "fitted", "given"]
LandmarkMode = Literal["anchors", "unknown"]
StartMode = Literal["auto", "groundtruth", "landmarks"]
StepCovariances = Literal["written", "all"]
ClockMode = Literal["estimate", "off"]

DEG = math.pi / 180.0
#: Odometry sigma per 1 s step (x, y, theta) of the paper.
PAPER_ODOMETRY_SIGMA = np.array([0.05, 0.01, 5.0 * DEG])
#: Range-bearing sigma (range m, bearing rad) of the paper.
PAPER_RANGE_BEARING_SIGMA = np.array([0.08, 2.0 * DEG])
#: Calibration noise of the uncalibrated mode (translation per axis m, rotation rad) and the
#: sigma of the calibration priors.
CALIBRATION_NOISE = (0.05, 10.0 * DEG)
#: First-pose prior sigma (m, rad): at the ground truth / at a landmark fit.
START_SIGMA_GROUNDTRUTH = (0.01, 1.0 * DEG)
START_SIGMA_LANDMARKS = (1.0, 90.0 * DEG)
#: ... at a landmark fit with ``landmarks="unknown"`` (no anchors: the start is the gauge; about
#: the fit's accuracy on dataset 6, 0.6 m / 10 deg at worst).
START_SIGMA_LANDMARKS_UNKNOWN = (0.3, 10.0 * DEG)
#: Prior sigma of the odometry calibration (command delay s, log turn-rate scale) about (0, 0).
ODOMETRY_CALIBRATION_SIGMA = np.array([0.25, 0.2])
#: Central-difference steps of :func:`odometry_at` (delay s, log turn-rate scale).
ODOMETRY_GRADIENT_STEP = (0.02, 0.01)
#: Without a sliding window, the odometry factors of this many past steps are re-linearised in
#: the odometry calibration at every step (:meth:`PlanarTeam.recentre_odometry`).
ODOMETRY_RECENTRE_STEPS = 30
#: ... and :func:`batch_reference` re-linearises all of them and solves again this many times.
ODOMETRY_RECENTRE_SOLVES = 2
#: Clock offsets (docs/time.md): the prior std (s) of a robot's offset where TOPICS.toml gives none.
CLOCK_OFFSET_STD = 1.0
#: The coarse search's grid step (s) and robust cost cap (m): a detection off by more counts as this much.
CLOCK_SEARCH_STEP = 0.02
CLOCK_SEARCH_CAP = 0.5
#: ... and the detection noise (m) its cost is scaled by against the offsets' priors (dataset 6's fitted
#: range sigma, ~0.25 m, which also holds the pilot's position error)
CLOCK_SEARCH_SIGMA = 0.25
#: ... and the std (s) taken for the offsets it finds (the first-pose priors at the ground truth widen by it)
CLOCK_SEARCH_STD = 0.1
#: Floors and ceilings of fitted range-bearing sigmas (m, rad). The ceiling guards against a
#: pilot whose calibration has not converged: on dataset 1 (cameras apparently yawed by up to
#: ~10 deg) the uncapped fit gave 7.6-15.7 deg bearing sigmas, and the solve with them fitted
#: the landmarks worse (residual scale 2.6-4.5 deg) than with the paper's 2 deg (1.2-1.8 deg).
#: On dataset 6 the ATE is flat in the bearing sigma from 1 to 5 deg.
FITTED_SIGMA_FLOOR = np.array([0.02, 0.25 * DEG])
FITTED_SIGMA_CEILING = np.array([0.5, 5.0 * DEG])
#: Floor of the fitted odometry heading sigma per step (rad); its ceiling is the paper's.
FITTED_ODOMETRY_HEADING_FLOOR = 0.25 * DEG


@dataclass
class PlanarConfig(SolverConfig):
    """Settings of the MR.CLAM solve: a :class:`~swarmcal.team.SolverConfig` (its fields mean what
    they mean there) with MR.CLAM's defaults (fitted noise, Huber, W = 30, local covariances, iterate to convergence,
    the smoothed output) and the model's own settings:

    * ``subsample`` (s) step period;
    * ``noise`` "fitted" | "paper" (package docstring), ``range_sigma`` / ``bearing_sigma_deg``
      overriding the paper's range-bearing sigmas, ``fit_seconds`` / ``fit_holdout`` /
      ``fit_correlation`` the fit's pilot length, held-out fraction and correlation inflation;
      ``fit_odometry_heading``: the fit measures the odometry's heading sigma too;
    * ``calib_noise`` (a perturbed calibration guess); ``odometry_calibration``: estimate each
      robot's command delay and turn-rate scale too (package docstring, "Odometry calibration");
    * ``landmarks`` "anchors" | "unknown"; ``start`` "auto" | "groundtruth" | "landmarks";
    * ``shift_measurements`` / ``shift_target`` / ``merge_detections``: the detection
      preprocessing (package docstring);
    * ``clock_offsets`` "estimate" | "off": each robot's clock offset (s) against the first robot's,
      estimated online (:mod:`swarmcal.mrclam.clock`, docs/time.md) with the prior std ``clock_offset_std``
      (one for all, or one per robot), started by a coarse search over ``[-clock_search, clock_search]``
      s on a landmark-only pilot of the first ``clock_search_seconds``;
    * ``seed`` also draws the calibration noise and the fit's held-out detections;
    * ``step_covariances``: the outputs whose covariances ``covariance`` computes as the steps go
      (:class:`~swarmcal.team.Recorder`): "written", only those of ``output`` (with the smoothed output
      and joint marginalisation, none per step: the smoothed covariances start from the window's at the
      end), or "all" three; the others are the beliefs'.
    """

    iters_per_step: int = 10
    max_iters_per_step: int = 100
    converge_tol: float = 0.1
    robust: RobustKernel = "huber"
    window: int | None = 30
    #: each robot's exact local marginals, what a robot process computes: on dataset 6 within 0.07 of
    #: Perturb-and-MAP's mean z^2 at a fifth of its cost (docs/results.md, "MR.CLAM")
    covariance: str = "local"
    subsample: float = 1.0
    noise: NoiseMode = "fitted"
    odometry_calibration: bool = False
    calib_noise: bool = False
    landmarks: LandmarkMode = "anchors"
    start: StartMode = "auto"
    shift_measurements: bool = True
    shift_target: bool = True
    merge_detections: bool = True
    range_sigma: float | None = None
    bearing_sigma_deg: float | None = None
    fit_seconds: float = 240.0
    fit_holdout: float = 0.25
    fit_correlation: bool = True
    fit_odometry_heading: bool = True
    #: with ``noise="given"``: each robot's (range m, bearing rad) sigmas, e.g. a fitted model
    range_bearing_sigma: list | None = None
    #: with ``noise="given"``: the odometry's (x m, y m, theta rad) sigmas per step (None: the paper's)
    odometry_sigma: list | None = None
    clock_offsets: ClockMode = "off"
    clock_offset_std: float | list = CLOCK_OFFSET_STD
    clock_search: float = 0.0
    clock_search_seconds: float = 240.0
    #: "written": the method's covariances for ``output`` only, the beliefs' for the others, whose local
    #: solve at every step took 6 of 28 s CPU on dataset 6 (docs/performance.md); "all": for every output
    step_covariances: StepCovariances = "written"

    def __post_init__(self) -> None:
        super().__post_init__()
        checks = {"noise": ("paper", "fitted", "given"), "landmarks": ("anchors", "unknown"),
                  "start": ("auto", "groundtruth", "landmarks"), "step_covariances": ("written", "all"),
                  "clock_offsets": ("estimate", "off")}
        for name, allowed in checks.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; expected one of {', '.join(allowed)}")
        if self.noise == "given" and self.range_bearing_sigma is None:
            raise ValueError("noise 'given' needs range_bearing_sigma (each robot's range and bearing sigmas)")
        if not self.subsample > 0:
            raise ValueError(f"subsample must be positive, got {self.subsample}")
        if not (np.asarray(self.clock_offset_std, dtype=float) > 0).all():
            raise ValueError(f"clock_offset_std must be positive (s), got {self.clock_offset_std!r}")
        if not (self.clock_search >= 0 and self.clock_search_seconds > 0):
            raise ValueError(f"clock_search must be >= 0 and clock_search_seconds > 0, got {self.clock_search!r}, "
                             f"{self.clock_search_seconds!r}")
        if self.odometry_sigma is not None:
            sigma = np.asarray(self.odometry_sigma, dtype=float)
            if self.noise != "given" or sigma.shape != (3,) or not (sigma > 0).all():
                raise ValueError(f"odometry_sigma must be 3 positive sigmas (x m, y m, theta rad), with noise "
                                 f"'given'; got {self.odometry_sigma!r} with noise {self.noise!r}")

    def odometry_sigmas(self) -> np.ndarray:
        """The odometry's sigmas ``(3,)`` per step: ``odometry_sigma`` when given, else the paper's at the
        step period."""
        if self.odometry_sigma is not None:
            return np.asarray(self.odometry_sigma, dtype=float)
        return PAPER_ODOMETRY_SIGMA * math.sqrt(self.subsample)
