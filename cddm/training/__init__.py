"""Training: configurations, the Learner (optimiser, schedule, EMA, resumable
state), pretraining and distillation."""
