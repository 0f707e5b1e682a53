"""Sub-commands of the ``mdgd`` CLI (see :mod:`mdgd_pyg.cli`)."""
