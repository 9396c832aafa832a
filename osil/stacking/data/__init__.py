"""Stacking data: demonstration datasets and their keys, the task splits a run reads, held-out
and relabelled demonstrations. Imports the world and the family's config below it."""
