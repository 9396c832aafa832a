"""Stacking reports: tables, figures, workload and the studies of notebook 04. The top wing:
nothing else of ``osil.stacking`` imports it."""
