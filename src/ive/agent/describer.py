"""The VLM-backed Scene Describer: camera views -> scene graph, with the paper's describer prompt.

It knows the chat protocol, the prompt templates and the reply parser; nothing of simulators,
memory or the loop.
"""

from __future__ import annotations

from collections.abc import Iterable

from ive.models.base import ChatModel, ImagePart
from ive.scene.graph import DEFAULT_RELATIONS, RelationVocabulary, SceneGraph
from ive.world import Observation

from .conversation import Conversation, OnCall
from .images import view_images, with_images_note
from .parsing import read_describer_reply
from .prompting import allowed_relations, objects_block, qna_block, relations_example, render
from .scene_text import SceneText
from .types import ModelCall


class VLMDescriber:
    """`Describer` that asks a vision-language model for the scene graph of the current views.

    One user turn carries the rendered describer prompt and every camera view (PNG, top then
    front; at the observation's `model_views` size when it has them); the reply's ``<start_graph>``
    block is read over `objects`. With `scene_text` (a text-only model) no image is sent: the turn
    ends with the views' measured geometry as text instead (`SceneText.geometry`), no relations. An
    unusable reply is re-asked with its parse error up to `max_reasks` times, then `describe` raises
    `ModuleFailed`. `last_calls` holds the latest `describe`'s model calls; `on_call` receives each
    as it is made.
    """

    module = "describer"

    def __init__(
        self,
        model: ChatModel,
        objects: Iterable[str],
        relations: RelationVocabulary = DEFAULT_RELATIONS,
        *,
        max_reasks: int = 2,
        temperature: float = 0.0,
        max_tokens: int = 2048,
        grammar: str | None = None,
        on_call: OnCall | None = None,
        scene_text: SceneText | None = None,
    ) -> None:
        self.objects = tuple(objects)
        self.relations = relations
        self.scene_text = scene_text
        self.conversation = Conversation(model, self.module, max_reasks, temperature, max_tokens, grammar, on_call)

    @property
    def last_calls(self) -> tuple[ModelCall, ...]:
        return self.conversation.last_calls

    def prompt(self) -> str:
        """The rendered describer prompt (the same for every observation of a scene)."""
        objects = self.objects
        return render(
            "describer",
            global_objects_here=objects_block(objects),
            qna_for_object_relation=qna_block(objects),
            allowed_relations=allowed_relations(self.relations),
            relations_example=relations_example(self.relations),
        )

    def turn(self, observation: Observation) -> tuple[str, tuple[ImagePart, ...]]:
        """What `describe` sends for `observation`: the prompt's text and the images (none with `scene_text`)."""
        if self.scene_text is not None:
            return f"{self.prompt().rstrip()}\n---\n{self.scene_text.geometry(observation)}", ()
        images = view_images(observation)
        return with_images_note(self.prompt(), images), images

    def describe(self, observation: Observation) -> SceneGraph:
        """The scene graph G_t of `observation`; raises `ModuleFailed` when no reply could be used."""
        text, images = self.turn(observation)
        return self.conversation.ask(text, images, self._parse)

    def _parse(self, reply: str) -> tuple[SceneGraph, tuple[str, ...]]:
        reading = read_describer_reply(reply, self.objects, self.relations)
        return reading.graph, reading.problems
