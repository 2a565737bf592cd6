"""Draws the README's tangram picture: a seeded tangram layout before and after the offline IVE explored it.

Runs ``ive explore --preset tangram`` for 40 interactions (seed 0, frames saved) into a temporary directory,
then puts the first top view beside the one in which the agent saw the most edge contacts, with that
view's contacts as the agent described them (its own vocabulary, not the evaluation oracle's).

    python docs/tangram_figure.py                       # writes docs/images/tangram_explored.png
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.image import imread

from ive.methods import config_for, explore
from ive.perception import EDGE_CONTACT
from ive.runs.store import RunStore
from ive.scene.graph import parse_recorded


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "images" / "tangram_explored.png")
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "tangram"
        explore(config_for("ive", preset="tangram", steps=args.steps, seed=0, save_frames=True), run)
        with RunStore.open(run / "run.sqlite") as store:
            steps = list(store.steps())
        graphs = {s.step: parse_recorded(s.agent_graph) for s in steps}

        def contacts(step: int) -> list[str]:
            return [
                f"{e.subject} / {e.object}: {e.relation.removeprefix(EDGE_CONTACT).strip(' ()')}"
                for e in graphs[step].edges
                if e.relation.startswith(EDGE_CONTACT)
            ]

        best = max(graphs, key=lambda step: (len(contacts(step)), -step))
        figure, axes = plt.subplots(1, 2, figsize=(10, 3.4))
        views = [
            (run / "frames" / "episode000_start_top.png", "the layout (top view)"),
            (run / "frames" / f"step{best:05d}_top.png", f"after {best + 1} interactions"),
        ]
        for ax, (path, title) in zip(axes, views, strict=True):
            ax.imshow(imread(path), interpolation="nearest")
            ax.set_title(title, fontsize=10)
            ax.axis("off")
        seen = "\n".join(contacts(best))
        figure.text(0.5, 0.02, f"the agent's edge contacts:\n{seen}", ha="center", va="bottom", fontsize=8)
        figure.subplots_adjust(bottom=0.34, top=0.9, wspace=0.05)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(args.out, dpi=130)
    print(f"wrote {args.out} (step {best}: {len(contacts(best))} contacts)")


if __name__ == "__main__":
    main()
