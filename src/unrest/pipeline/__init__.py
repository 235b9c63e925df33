"""``unrest fit`` (running a method's stages, ``unrest.methods``), the collection of datasets,
the ``unrest demo`` job and the benchmark, above every model package."""
