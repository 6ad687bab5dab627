"""Evaluation: best-of-N metrics, checkpoint evaluation, model cost and the machine description."""
