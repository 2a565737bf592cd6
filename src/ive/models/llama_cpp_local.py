"""A GGUF model run in this process by llama-cpp-python (the optional extra ``local``).

The chat template comes from the model file unless ``chat_format`` names one; a multimodal
projector (``clip_model_path``) makes it see images. Grammars are applied with llama.cpp's GBNF.
Nothing here knows about prompts; llama-cpp-python is imported only when a model is made.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from .base import ChatRequest, Completion, ModelError, Usage
from .openai_compat import MAX_REPLY_CHARS, cap_reply, failed_after, to_openai_message

logger = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'ive[local]' (or: pip install 'llama-cpp-python[server]>=0.3,<0.4')"


def _import_llama_cpp() -> Any:
    try:
        import llama_cpp
    except ImportError as error:
        raise ModelError(f"the in-process llama.cpp backend needs llama-cpp-python: {INSTALL_HINT}") from error
    return llama_cpp


class LlamaCppChatModel:
    """A chat model in process: any GGUF file, optionally with a multimodal projector.

    Args:
        model_path: the GGUF weights.
        chat_format: a llama-cpp-python chat format name (``"gemma"``, ``"chatml"``...); None takes
            the template stored in the model file (a file without one gets llama-cpp-python's
            fallback format, with a warning: some GGUFs, such as the Gemma 3 270M package's, have none).
        clip_model_path: a multimodal projector (mmproj GGUF); images are then shown to the model
            through `chat_handler` (default: llama-cpp-python's generic ``MTMDChatHandler``, which
            uses the model's chat template; ``Llava15ChatHandler`` on older releases). Without
            one, images in a request are an error rather than silently dropped.
        chat_handler: a llama-cpp-python chat handler class for the projector (``Llava16ChatHandler``,
            ``Qwen25VLChatHandler``...), or an instance.
        n_ctx, n_threads, seed, n_gpu_layers: llama.cpp's own settings (n_threads None: half the
            cores, llama-cpp-python's default; more threads than free cores decode slower).

    Raises:
        ModelError: llama-cpp-python is not installed, or a file is missing or unreadable.
        ValueError: a handler class without a projector to load.
    """

    def __init__(
        self,
        model_path: str | Path,
        *,
        chat_format: str | None = None,
        clip_model_path: str | Path | None = None,
        chat_handler: Any = None,
        n_ctx: int = 8192,
        n_threads: int | None = None,
        seed: int = 0,
        n_gpu_layers: int = 0,
        verbose: bool = False,
    ) -> None:
        llama_cpp = _import_llama_cpp()
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise ModelError(f"no GGUF model file at {self.model_path}")
        if isinstance(chat_handler, type) and clip_model_path is None:
            raise ValueError(f"chat_handler {chat_handler.__name__} needs clip_model_path (the projector it loads)")
        self.seed = seed
        handler = None
        if clip_model_path is not None:
            handler = _projector_handler(chat_handler, Path(clip_model_path), verbose)
        elif chat_handler is not None and not isinstance(chat_handler, type):
            handler = chat_handler
        self.multimodal = handler is not None
        try:
            self._llama = llama_cpp.Llama(
                model_path=str(self.model_path),
                chat_format=chat_format,
                chat_handler=handler,
                n_ctx=n_ctx,
                n_threads=n_threads,
                seed=seed,
                n_gpu_layers=n_gpu_layers,
                verbose=verbose,
            )
        except (ValueError, RuntimeError, OSError) as error:
            raise ModelError(f"llama.cpp could not load {self.model_path}: {error}") from error
        self.chat_format = self._llama.chat_format
        if chat_format is None and handler is None and not self._llama.metadata.get("tokenizer.chat_template"):
            # llama-cpp-python then formats with a generic fallback, which a model may not follow.
            logger.warning(
                "%s stores no chat template; llama-cpp-python falls back to %r: pass chat_format=... (e.g. 'gemma')",
                self.model_path.name,
                self.chat_format,
            )
        self._grammar_class = llama_cpp.LlamaGrammar
        self._grammars: dict[str, Any] = {}
        self._lock = threading.Lock()  # a llama.cpp context serves one request at a time

    @property
    def name(self) -> str:
        return self.model_path.name

    @property
    def accepts_grammar(self) -> bool:
        """Always: llama.cpp applies GBNF grammars itself."""
        return True

    def __repr__(self) -> str:
        return f"LlamaCppChatModel({str(self.model_path)!r}, multimodal={self.multimodal})"

    def complete(self, request: ChatRequest) -> Completion:
        """Answer `request` in process; a grammar, when given, constrains every token.

        Raises:
            ModelError: images without a projector, an invalid grammar, or llama.cpp failing.
        """
        if not self.multimodal and any(m.images for m in request.messages):
            raise ModelError(
                f"{self.name} has no multimodal projector, so it cannot see the request's images: "
                "pass clip_model_path=... (an mmproj GGUF)"
            )
        kwargs: dict[str, Any] = {
            "messages": [to_openai_message(m) for m in request.messages],
            "temperature": request.temperature,
            "max_tokens": request.max_tokens,
            "seed": self.seed,
        }
        if request.grammar is not None:
            kwargs["grammar"] = self._grammar(request.grammar)
        started = time.perf_counter()
        with self._lock:
            try:
                response = self._llama.create_chat_completion(**kwargs)
            except (ValueError, RuntimeError) as error:
                raise failed_after(ModelError(f"llama.cpp failed on {self.name}: {error}"), started) from error
        latency = time.perf_counter() - started
        choice = response["choices"][0]
        usage = response.get("usage") or {}
        return Completion(
            text=cap_reply(choice["message"].get("content") or "", MAX_REPLY_CHARS),
            model=self.name,
            usage=Usage(int(usage.get("prompt_tokens", 0)), int(usage.get("completion_tokens", 0))),
            latency_s=latency,
            cost_usd=0.0,
            finish_reason=choice.get("finish_reason") or "",
        )

    def _grammar(self, text: str) -> Any:
        grammar = self._grammars.get(text)
        if grammar is None:
            try:
                grammar = self._grammar_class.from_string(text, verbose=False)
            except (ValueError, RuntimeError) as error:
                raise ModelError(f"invalid GBNF grammar: {error}") from error
            self._grammars[text] = grammar
        return grammar


def _projector_handler(chat_handler: Any, clip_model_path: Path, verbose: bool) -> Any:
    if not clip_model_path.is_file():
        raise ModelError(f"no multimodal projector file at {clip_model_path}")
    if chat_handler is not None and not isinstance(chat_handler, type):
        return chat_handler
    if chat_handler is None:
        from llama_cpp import llama_chat_format

        # The generic libmtmd handler (llama-cpp-python >= 0.3.2x) formats with the model's own
        # chat template; older releases only have the per-family LLaVA-style handlers.
        chat_handler = getattr(llama_chat_format, "MTMDChatHandler", None) or llama_chat_format.Llava15ChatHandler
    try:
        return chat_handler(clip_model_path=str(clip_model_path), verbose=verbose)
    except (ValueError, RuntimeError, OSError) as error:
        raise ModelError(f"could not load the multimodal projector {clip_model_path}: {error}") from error
