"""The VLM-backed Explorer: imagine a novel scene graph and the skills to reach it (paper's prompt).

It knows the chat protocol, the prompt templates, the skill language and the reply parser; nothing
of simulators (a grid-overlay image arrives as data), memory internals or the loop.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np

from ive.models.base import ChatModel, ImagePart
from ive.scene.graph import DEFAULT_RELATIONS, RelationVocabulary
from ive.tools import DEFAULT_TOOLS, CellParam, ToolRegistry
from ive.world import Observation

from .conversation import Conversation, OnCall
from .images import grid_image_part, view_images, with_images_note
from .parsing import parse_explorer_reply
from .prompting import (
    action_history_block,
    action_sequence_example,
    allowed_relations,
    feedback_block,
    graph_block,
    objects_block,
    relations_block,
    relations_example,
    render,
    scene_graph_history_block,
)
from .scene_text import SceneText
from .types import ExplorerContext, ModelCall, Proposal

GridRenderer = Callable[[Observation], np.ndarray]
"""Draws the region grid over a view of the observation: (H, W, 3) uint8 (the world's owner provides it)."""


def uses_cells(tools: ToolRegistry) -> bool:
    """Whether any registered tool takes a grid cell (then the grid overlay image is sent)."""
    return any(isinstance(param, CellParam) for spec in tools for param in spec.params)


class VLMExplorer:
    """`Explorer` that asks a vision-language model for a desired scene graph and <= N skills.

    One user turn carries the rendered explorer prompt (current graph, retrieved graphs, action
    history, action types from `tools`), the verifier's feedback on this step's rejected plans
    when there is any, and the camera views (at the observation's `model_views` size when it has
    them); when the tools use grid cells, also the grid overlay (`ExplorerContext.grid_image`, else
    `grid_renderer(observation)` if given). With `scene_text` (a text-only model) no image is sent:
    the scene as text (`SceneText.scene`: places, occupied cells, perceived graph) comes after the
    paper's prompt, before any feedback. The reply is read
    with `parse_explorer_reply` (skills cut to `max_skills`). Unusable replies are re-asked up to
    `max_reasks` times, then `propose` raises `ModuleFailed`. `last_calls` holds the latest
    `propose`'s model calls; `on_call` receives each as it is made.
    """

    module = "explorer"

    def __init__(
        self,
        model: ChatModel,
        objects: Iterable[str],
        tools: ToolRegistry = DEFAULT_TOOLS,
        max_skills: int = 4,
        relations: RelationVocabulary = DEFAULT_RELATIONS,
        *,
        grid_renderer: GridRenderer | None = None,
        max_reasks: int = 2,
        temperature: float = 0.0,
        max_tokens: int = 2048,
        grammar: str | None = None,
        on_call: OnCall | None = None,
        scene_text: SceneText | None = None,
    ) -> None:
        if max_skills < 1:
            raise ValueError(f"max_skills must be >= 1, got {max_skills}")
        self.objects = tuple(objects)
        self.tools = tools
        self.max_skills = max_skills
        self.relations = relations
        self.grid_renderer = grid_renderer
        self.scene_text = scene_text
        self.conversation = Conversation(model, self.module, max_reasks, temperature, max_tokens, grammar, on_call)

    @property
    def last_calls(self) -> tuple[ModelCall, ...]:
        return self.conversation.last_calls

    def prompt(self, context: ExplorerContext) -> str:
        """The text of the explorer's turn for `context`: the paper's prompt, the scene as text (with
        `scene_text`), then any feedback."""
        text = render(
            "explorer",
            num_steps_here=str(self.max_skills),
            global_objects_here=objects_block(self.objects),
            action_types=self.tools.action_types_block().rstrip(),
            current_scene_graph=graph_block(context.current),
            scenegraph_history=scene_graph_history_block(context.retrieved),
            action_history=action_history_block(context.action_history),
            action_sequence_example=action_sequence_example(self.tools),
            scenegraph_relations=relations_block(self.relations),
            allowed_relations=allowed_relations(self.relations),
            relations_example=relations_example(self.relations),
        )
        if self.scene_text is not None:
            text = f"{text.rstrip()}\n---\n{self.scene_text.scene(context.observation)}"
        if not context.feedback:
            return text
        feedback = render("explorer_feedback", verifier_feedback=feedback_block(context.feedback))
        return f"{text.rstrip()}\n---\n{feedback}"

    def images(self, context: ExplorerContext) -> tuple[ImagePart, ...]:
        """The camera views, then the grid overlay when the tools use cells and one is available; none
        with `scene_text`."""
        if self.scene_text is not None:
            return ()
        parts = view_images(context.observation)
        if not uses_cells(self.tools):
            return parts
        grid = context.grid_image
        if grid is None and self.grid_renderer is not None:
            grid = self.grid_renderer(context.observation)
        return parts if grid is None else (*parts, grid_image_part(grid))

    def reseed(self, seed: Sequence[int] | int) -> None:
        """Nothing to reseed: what varies is the model's reply, which record/replay makes repeatable."""

    def propose(self, context: ExplorerContext) -> Proposal:
        """A `Proposal` for `context`; raises `ModuleFailed` when no reply could be used."""
        images = self.images(context)

        def parse(reply: str) -> tuple[Proposal, tuple[str, ...]]:
            proposal = parse_explorer_reply(
                reply, self.objects, context.current, self.tools, self.max_skills, self.relations
            )
            return proposal, proposal.problems

        return self.conversation.ask(with_images_note(self.prompt(context), images), images, parse)
