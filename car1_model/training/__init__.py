"""Training and evaluating CaR1: the trainer, losses, metrics, the run folder and its
checkpoints, DDP helpers, profiling, and the robustness suite."""
