"""Stacking learning: the network, the policy around it, evaluation, DAgger, training and the
run object that names every cached result. Imports the data and the world below it."""
