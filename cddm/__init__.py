"""Collaborative-Distilled Diffusion Models for trajectory prediction."""

__version__ = "0.1.0"
