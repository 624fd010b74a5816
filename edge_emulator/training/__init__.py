"""Training: schedules, the shared loop pieces, source training and its command."""

from .loop import accuracy, batch_indices, forward, infinite_indices, make_optimizer, predict, set_train_mode
from .schedules import annealed_lr, apply_annealing, warmup_delta
from .source import train_source

__all__ = ["accuracy", "batch_indices", "forward", "infinite_indices", "make_optimizer", "predict",
           "set_train_mode", "annealed_lr", "apply_annealing", "warmup_delta", "train_source"]
