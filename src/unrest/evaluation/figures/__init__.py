"""The paper's figures, one module per family; each figure function writes one PNG
(matplotlib, Agg backend) and returns the numbers it drew, so that a test or a closing note can
quote them. ``unrest.evaluation.report`` finds a directory's inputs and draws them all.

* ``dataset``: the u_t distribution (Fig. 7a), u_t along dataset episodes (Fig. 5, 7b-c), the
  lengths of certain and uncertain parts (Fig. 9);
* ``calibration``: the return ensembles' calibration (Fig. 8);
* ``rollouts``: u_psi along the planner's episodes with rendered frames (Fig. 5, 7d-e);
* ``sensitivity``: a metric against H and eps (Fig. 10);
* ``diagnostics``: the figure of ``unrest diagnose``;
* ``style``: the colours and the helpers every family draws with.
"""
