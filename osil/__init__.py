"""osil: One-Shot Imitation Learning (Duan et al., 2017), reproduced."""

__version__ = "0.1.0"
