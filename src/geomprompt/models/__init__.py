"""Models: the prompt modules and the frozen RGB-D segmenters."""

from geomprompt.models.registry import create_model, list_models, model_family, register_model

__all__ = ["create_model", "list_models", "model_family", "register_model"]
