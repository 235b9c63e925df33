"""Acting with a decision model: the uncertainty-guided planner (Algorithm 1), DT and BC alike.
Loading one from a fitted run is the run's method's business (``unrest.methods.load_planner``)."""

from unrest.planning.planner import BatchPlanner, Planner

__all__ = ["BatchPlanner", "Planner"]
