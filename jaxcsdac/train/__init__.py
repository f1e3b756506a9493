"""Training: the scanned loop (``make_train``), run management and the CLI."""

from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.loop import Trainer, TrainState, make_train

__all__ = ["TrainConfig", "TrainState", "Trainer", "make_train"]
