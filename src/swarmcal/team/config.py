"""The solver settings shared by every team: the GBP schedule, the window and what is written."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from swarmcal.gbp.graph import Backend, GBPConfig
from swarmcal.gbp.robust import Regulariser, RobustKernel

RegulariserSchedule = Literal["bounded", "paper", "off"]
Formulation = Literal["restructured", "four_variable"]
MarginalMode = Literal["joint", "messages"]
Output = Literal["filter", "lagged", "smoothed"]
OUTPUTS: tuple[Output, ...] = ("filter", "lagged", "smoothed")


@dataclass
class SolverConfig:
    """Settings of the distributed solve; defaults are the paper's (DCS, 30% dropout, 30 iterations).

    * ``iters_per_step`` GBP iterations after each step at least, then more until no pose moves by
      ``converge_tol`` of its standard deviation, ``max_iters_per_step`` in all (``0``: exactly
      ``iters_per_step``, the paper's fixed schedule);
    * ``window``: steps kept in the graph (``None``: the whole log, the paper's protocol); the
      steps that leave it are eliminated by ``marginalisation`` ("joint": exactly, per robot, into
      one dense factor; "messages": folded into the kept neighbours' priors);
    * ``output``: the trajectory written: "filter" (each step right after its iterations),
      "lagged" (when it leaves the window) or "smoothed" (the whole log at the end; with a window
      each robot keeps the conditional of every step it eliminated, a few hundred bytes a step);
    * ``final_iters``: after the last step, iterate on (at most this many more iterations) until the
      remaining move of the poses, extrapolated from the geometric decay of successive blocks' moves,
      is below ``final_tol`` standard deviations (:func:`~swarmcal.team.solve.converge`). Loopy GBP
      reaches the fixed point of the centralised solution, but the team-wide drift along the
      trajectories is its slowest mode (a time constant growing with the square of the log's
      length); ``0`` stops with the last step's iterations (the paper's protocol);
    * ``batch``: the whole graph at once, ``batch_iterations`` iterations;
    * ``comm_failure`` / ``comm_range``: the communication model (:mod:`swarmcal.team.comm`).
    """

    iters_per_step: int = 30
    max_iters_per_step: int = 0
    converge_tol: float = 0.0
    calibrate: bool = True
    robust: RobustKernel = "dcs"
    dcs_phi: float = 10.0
    huber_k: float = 1.345
    dropout_internal: float = 0.3
    dropout_external: float = 0.3
    damping: float = 0.0
    regulariser: RegulariserSchedule = "bounded"
    comm_failure: float = 0.0
    comm_range: float = float("inf")
    calib_sigma: float = 1e-3
    final_iters: int = 3000
    final_tol: float = 0.03
    window: int | None = None
    marginalisation: MarginalMode = "joint"
    output: Output = "smoothed"
    batch: bool = False
    batch_iterations: int = 300
    seed: int = 0
    backend: Backend = "auto"
    #: threads of the compiled GBP iteration on graphs of 4,000+ factor rows (0: ``$SWARMCAL_THREADS``,
    #: else one per core; :class:`~swarmcal.gbp.GBPConfig`)
    threads: int = 0
    #: how the written marginal covariances are computed (:mod:`swarmcal.marginals`): "pam"
    #: (Perturb-and-MAP), "local" (each robot's exact local marginals) or "beliefs" (GBP's own)
    covariance: str = "pam"

    def __post_init__(self) -> None:
        checks = {"marginalisation": ("joint", "messages"), "output": OUTPUTS,
                  "regulariser": ("bounded", "paper", "off"), "robust": ("dcs", "huber", "none"),
                  "backend": ("auto", "numba", "numpy"), "covariance": ("pam", "local", "beliefs")}
        for name, allowed in checks.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; expected one of {', '.join(allowed)}")
        if self.window is not None and (type(self.window) is not int or self.window < 2):
            raise ValueError(f"window must be a whole number of steps, at least 2, got {self.window!r}")
        for name in ("iters_per_step", "max_iters_per_step", "final_iters", "batch_iterations", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be at least 0, got {getattr(self, name)}")
        for name, top in (("dropout_internal", 1.0), ("dropout_external", 1.0), ("damping", 1.0),
                          ("comm_failure", 1.0 + 1e-12)):
            if not 0.0 <= getattr(self, name) < top:
                raise ValueError(f"{name} must be in [0, 1{']' if top > 1 else ')'}, got {getattr(self, name)}")
        for name in ("converge_tol", "final_tol", "calib_sigma", "dcs_phi", "huber_k"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be at least 0, got {getattr(self, name)}")

    @property
    def keeps_conditionals(self) -> bool:
        """Whether a windowed solve keeps the conditionals that the smoothed output needs."""
        return self.output == "smoothed" and self.marginalisation == "joint"

    def gbp_config(self) -> GBPConfig:
        reg = {"bounded": Regulariser(), "paper": Regulariser.paper(), "off": Regulariser.off()}[self.regulariser]
        return GBPConfig(regulariser=reg, dropout_internal=self.dropout_internal,
                         dropout_external=self.dropout_external, damping=self.damping,
                         dcs_phi=self.dcs_phi, huber_k=self.huber_k, seed=self.seed, backend=self.backend,
                         threads=self.threads)
