"""u_t and what is built on it: the KL between the return ensembles, batched labelling,
segmentation into certain and uncertain parts, and the test-time predictors u_psi."""
