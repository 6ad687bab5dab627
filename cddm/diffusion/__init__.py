"""Diffusion maths with no networks: noise schedule, parameterisations,
DDIM sampler, training objectives and the distillation target."""
