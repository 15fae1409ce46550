"""The error of Deep R-learning's modules (replay buffer, update rule, trainer, resume file)."""


class RLearningError(ValueError):
    """Settings or state that Deep R-learning cannot use."""
