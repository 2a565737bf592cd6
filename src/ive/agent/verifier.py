"""The VLM-backed Verifier: judge a proposal from the transition history, with the paper's prompt.

It knows the chat protocol, the prompt templates, the skill language and the reply parser; nothing
of simulators, memory internals or the loop.
"""

from __future__ import annotations

from collections.abc import Iterable

from ive.models.base import ChatModel
from ive.tools import DEFAULT_TOOLS, ToolRegistry

from .conversation import Conversation, OnCall
from .images import view_images, with_images_note
from .parsing import parse_verifier_reply
from .prompting import graph_block, render, skills_block, transition_history_block
from .scene_text import SceneText
from .types import ModelCall, Verdict, VerifierContext


class VLMVerifier:
    """`Verifier` that asks a vision-language model whether a proposal is feasible.

    One user turn carries the rendered verifier prompt (action types from `tools`, the context's
    last h transitions), then the plan under review (ive's `verifier_plan` template: current graph,
    desired graph, action sequence; the paper's prompt has no slot for them), and the camera views
    (at the observation's `model_views` size when it has them). With `scene_text` (a text-only
    model) no image is sent: the scene as text (`SceneText.scene`) comes between the paper's prompt
    and the plan. The reply is read with `parse_verifier_reply`. Unusable replies are re-asked up to `max_reasks`
    times, then `verify` raises `ModuleFailed`. `last_calls` holds the latest `verify`'s model
    calls; `on_call` receives each as it is made. `history` bounds how many transitions are shown
    (the paper's h). `objects` is the scene's object list, as for the other modules; the prompt
    names objects only through the graphs and skills it shows.
    """

    module = "verifier"

    def __init__(
        self,
        model: ChatModel,
        objects: Iterable[str],
        tools: ToolRegistry = DEFAULT_TOOLS,
        history: int = 5,
        *,
        max_reasks: int = 2,
        temperature: float = 0.0,
        max_tokens: int = 2048,
        grammar: str | None = None,
        on_call: OnCall | None = None,
        scene_text: SceneText | None = None,
    ) -> None:
        if history < 0:
            raise ValueError(f"history must be >= 0, got {history}")
        self.objects = tuple(objects)
        self.tools = tools
        self.history = history
        self.scene_text = scene_text
        self.conversation = Conversation(model, self.module, max_reasks, temperature, max_tokens, grammar, on_call)

    @property
    def last_calls(self) -> tuple[ModelCall, ...]:
        return self.conversation.last_calls

    def prompt(self, context: VerifierContext) -> str:
        """The text of the verifier's turn for `context`: the paper's prompt, the scene as text (with
        `scene_text`), then the plan."""
        transitions = list(context.transitions)[-self.history :] if self.history else []
        text = render(
            "verifier",
            action_types=self.tools.action_types_block().rstrip(),
            transition_history=transition_history_block(transitions),
        )
        plan = render(
            "verifier_plan",
            current_scene_graph=graph_block(context.current),
            desired_scene_graph=graph_block(context.proposal.desired),
            action_sequence=skills_block(context.proposal.skills),
        )
        if self.scene_text is not None:
            text = f"{text.rstrip()}\n---\n{self.scene_text.scene(context.observation)}"
        return f"{text.rstrip()}\n---\n{plan}"

    def verify(self, context: VerifierContext) -> Verdict:
        """The `Verdict` on `context.proposal`; raises `ModuleFailed` when no reply could be used."""
        images = () if self.scene_text is not None else view_images(context.observation)
        return self.conversation.ask(with_images_note(self.prompt(context), images), images, _parse)


def _parse(reply: str) -> tuple[Verdict, tuple[str, ...]]:
    return parse_verifier_reply(reply), ()
