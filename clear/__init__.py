"""CLEAR: closed-loop RL finetuning of vision-language-action driving policies."""

__version__ = "0.1.0"
