"""The methods ``unrest fit`` trains and ``unrest evaluate`` drives, one entry each in the
registry (``registry``): its stages, its policy loader and its config section.

``decision`` holds UNREST, DT, BC, ESPER and ACT (a decision model acted on by the planner),
``marwil`` MARWIL (the worked example of a method's one home), ``baselines`` IQL, CQL, DoC,
SPLT and TT, ``shapes`` the stage and loader shapes the baselines share. The stages themselves:
``returns`` (stages 1-2: the return ensembles, u_t and the segmentation), ``policy`` (stage 3:
the decision model), ``guidance`` (stages 4-5: the truncated-return predictor and u_psi, which
only the planner reads); ``context`` is what every stage reads, ``batches`` its training
batches. Importing this package registers the built-in methods; ``register`` adds one of your
own (docs/extending.md).
"""

# In this order, the order ``--method``'s messages list them in.
from unrest.methods import decision, marwil, baselines  # noqa: F401, I001 (they register the methods)
from unrest.methods.context import FitContext
from unrest.methods.registry import (
    MethodEntry,
    PolicyLoader,
    Stage,
    check_fitted,
    checked_run,
    config_class,
    load_planner,
    load_policy,
    method_entry,
    read_run,
    register,
    registered,
    unregister,
)

__all__ = [
    "FitContext",
    "MethodEntry",
    "PolicyLoader",
    "Stage",
    "check_fitted",
    "checked_run",
    "config_class",
    "load_planner",
    "load_policy",
    "method_entry",
    "read_run",
    "register",
    "registered",
    "unregister",
]
