"""Model backends: one chat protocol, many implementations."""

from .base import ChatModel, ChatRequest, Completion, ImagePart, Message, ModelError, Usage

__all__ = ["ChatModel", "ChatRequest", "Completion", "ImagePart", "Message", "ModelError", "Usage"]
