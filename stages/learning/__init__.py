"""learning: what the neural stages (vae, animation) share: the trainer (logging, checkpoints, resume, determinism)."""
