"""How long a skill issued on the `ive play` page takes to show its new views (and scene graph).

Drives the page in headless Chromium (Playwright with Debian's /usr/bin/chromium): a person's study
session (human-novice by default, vima5) served on 127.0.0.1, its start screen passed, skills typed into
the box and sent with Enter, one after another. The views are the readable ones a participant sees
(`--image-size`, default 256x512: the world renders them at that size), not the simulator's 128x256.
For each skill, the page itself records when Enter was handled (`ivePlay.submittedAt`) and when the new
scene was fully on screen (both views decoded and swapped in, the perceived graph drawn where the mode
shows it: `ivePlay.rendered`); the script also times it from outside (key press to `body[data-shown]`).
Prints the median, 90th percentile and max of both, and the session's own share (its `execute` seconds
per command from the run store: simulator, perception, the readable render, the store).

    python benchmarks/bench_play.py [--skills 30] [--mode novice|expert|hand] [--image-size 256x512]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from ive.methods import config_for
from ive.play import PlayServer, PlaySession, create_app
from ive.runs.store import RunStore
from ive.world import parse_image_size

FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run"]  # fmt: skip

NOVICE = [
    "move(green star, Stacked On, yellow block)",
    "move(green star, C5)",
    "move(red round, To The Right Of, white heart)",
    "arrange(red round)",
    "move(blue ring, D8)",
    "move(white heart, B2)",
    "arrange(green star)",
    "move(yellow block, E9)",
]
HAND = [
    "hand(green star, C6, 0)",
    "hand(red round, 20, 35, 45)",
    "hand(white heart, B2, 0)",
    "hand(blue ring, 55, 10, 90)",
    "hand(yellow block, E9, 0)",
]


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skills", type=int, default=30)
    parser.add_argument("--mode", choices=("novice", "expert", "hand"), default="novice")
    parser.add_argument("--image-size", default="256x512", help="the views' size a person sees, HxW")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    skills = HAND if args.mode == "hand" else NOVICE
    size = parse_image_size(args.image_size)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        config = config_for(f"human-{args.mode}", steps=args.skills + 5, episode_length=1000, image_size=size)
        session = PlaySession.start(config, out)
        session.wait_ready()
        inside, outside = [], []
        with PlayServer(create_app(out, session)) as server, sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=chromium, args=FLAGS, headless=True)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(server.url)
            page.wait_for_function("Number(document.body.dataset.shown) >= 0")
            page.click("#start-button")  # the start screen: the sitting begins
            page.wait_for_selector("#start-screen", state="hidden")
            for i in range(args.skills):
                shown = int(page.evaluate("document.body.dataset.shown"))
                page.fill("#skill-input", skills[i % len(skills)])
                page.press("#skill-input", "Escape")
                begun = time.perf_counter()
                page.press("#skill-input", "Enter")
                page.wait_for_function(f"Number(document.body.dataset.shown) > {shown}", polling="raf")
                outside.append(time.perf_counter() - begun)
                rendered = page.evaluate("ivePlay.rendered[ivePlay.rendered.length - 1].t - ivePlay.submittedAt")
                inside.append(rendered / 1000)
            browser.close()
        session.close()
        with RunStore.open(out / "run.sqlite") as store:
            execute = [c.record["seconds"]["execute"] for c in store.cycles()]
    cores = os.cpu_count()
    print(
        f"ive play latency, {args.skills} skills (human-{args.mode}, study session, views {size[0]}x{size[1]}), "
        f"{platform.node()} ({platform.processor() or '?'}, {cores} cores)"
    )
    for label, values in (("in the page (Enter handled -> views shown)", inside),
                          ("from outside (key press -> data-shown)", outside),
                          ("the session's execute (simulator + perception + store)", execute)):  # fmt: skip
        print(f"  {label}: median {statistics.median(values) * 1000:.0f} ms, "
              f"p90 {percentile(values, 0.9) * 1000:.0f} ms, max {max(values) * 1000:.0f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
