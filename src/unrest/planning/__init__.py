"""Acting with a fitted run: the uncertainty-guided planner (Algorithm 1), DT and BC alike."""

from unrest.planning.load import load_batch_planner, load_planner
from unrest.planning.planner import BatchPlanner, Planner

__all__ = ["BatchPlanner", "Planner", "load_batch_planner", "load_planner"]
