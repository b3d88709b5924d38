"""The team: one graph over a pose group for every robot, its sliding window and its solve.

``config`` (the solver settings), ``comm`` (the communication model), ``graph`` (the team graph over
SE(2) or SE(3): ownership, steps, calibration, the window), ``solve`` (the one solve driver and its
three outputs), ``dataset`` (the team of a swarmcal dataset, 3D or 2D, and :func:`solve`).
"""

from swarmcal.team.comm import CommunicationModel
from swarmcal.team.config import OUTPUTS, Formulation, Output, RegulariserSchedule, SolverConfig
from swarmcal.team.dataset import SolveResult, Team, se3_sigma, solve
from swarmcal.team.graph import TeamGraph, edge_id, pose_sigma, split_edge_id
from swarmcal.team.solve import Recorder, Run, run

__all__ = ["OUTPUTS", "CommunicationModel", "Formulation", "Output", "RegulariserSchedule", "Run", "SolveResult",
           "SolverConfig", "Team", "TeamGraph", "Recorder", "edge_id", "pose_sigma", "run", "se3_sigma", "solve", "split_edge_id"]
